"""Starting the upose3d server from the toolkit's benchmark scripts.

Owns: launching ``upose3d serve`` on an ephemeral port and returning its base URL
from the "listening on http://ADDR" log line, stopping it, and a small JSON-over-HTTP client. The
scripts in ``training/scripts`` share them.
"""

from __future__ import annotations

import json
import os
import queue
import re
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

from . import paths

LISTEN_PATTERN = re.compile(r"listening on (http://\S+)")
DEFAULT_START_SECONDS = 120.0


def start_server(binary: Path, models: Path, data_dir: Path, rayon_threads: int, seconds: float = DEFAULT_START_SECONDS,
                 extra_args: tuple[str, ...] = ()):
    """``(process, base_url, log_lines, command)``; raises if the server exits or stays silent."""
    env = dict(os.environ, RAYON_NUM_THREADS=str(rayon_threads))
    cmd = [str(binary), "serve", "--port", "0", "--models", str(models), "--data-dir", str(data_dir), *extra_args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=paths.REPO_ROOT)
    lines: queue.Queue[str] = queue.Queue()
    log: list[str] = []

    def pump():
        for line in proc.stdout:
            log.append(line.rstrip())
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            if proc.poll() is not None:
                raise RuntimeError("server exited:\n" + "\n".join(log))
            continue
        match = LISTEN_PATTERN.search(line)
        if match:
            return proc, match.group(1), log, cmd
    proc.kill()
    raise RuntimeError(f"server did not log 'listening on' in {seconds:.0f} s:\n" + "\n".join(log))


def stop_server(proc: subprocess.Popen, seconds: float = 30.0) -> None:
    """Stops a server from ``start_server``: SIGTERM (graceful), SIGKILL after ``seconds``."""
    proc.terminate()
    try:
        proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        proc.kill()


class Http:
    """Calls the server; every call returns ``(status, json_or_text, headers, ms)``."""

    def __init__(self, base: str, timeout: float = 120.0):
        self.base = base.rstrip("/")
        self.timeout = timeout

    def call(self, method: str, path: str, body: bytes | None = None, ctype: str | None = "application/json"):
        req = urllib.request.Request(self.base + path, data=body, method=method)
        if body is not None and ctype:
            req.add_header("content-type", ctype)
        started = time.perf_counter()
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                status, raw, headers = resp.status, resp.read(), dict(resp.headers)
        except urllib.error.HTTPError as e:
            status, raw, headers = e.code, e.read(), dict(e.headers)
        elapsed = (time.perf_counter() - started) * 1e3
        try:
            doc = json.loads(raw) if raw else None
        except json.JSONDecodeError:
            doc = raw.decode(errors="replace")
        return status, doc, headers, elapsed
