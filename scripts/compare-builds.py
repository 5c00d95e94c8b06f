#!/usr/bin/env python3
"""Serve two builds of upose3d on the shipped models and compare their answers.

For a refactor that must not change behaviour: every README example request (and
each method on the triangulate example) goes to both servers; the responses must be
byte-identical once `timing_ms` is removed. Prints one line per request and exits 1
on any difference.

Usage: scripts/compare-builds.py OLD_BINARY NEW_BINARY
"""

import base64
import json
import re
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures"
TIMING = re.compile(rb',?"timing_ms":\{[^{}]*\}')


def start(binary: str, port: int, data: str) -> subprocess.Popen:
    process = subprocess.Popen(
        [binary, "serve", "--models", str(ROOT / "models"), "--port", str(port), "--data-dir", data],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    for _ in range(1500):
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health/ready", timeout=1):
                return process
        except OSError:
            time.sleep(0.04)
    process.kill()
    raise SystemExit(f"{binary} never became ready")


def call(port: int, method: str, path: str, body: bytes, content_type: str) -> tuple[int, bytes]:
    request = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", data=body, method=method, headers={"content-type": content_type}
    )
    try:
        with urllib.request.urlopen(request, timeout=120) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def requests() -> list[tuple[str, str, str, bytes, str]]:
    triangulate = json.loads((ROOT / "docs/examples/triangulate-request.json").read_text())
    out = []
    for method in ("upose3d", "mle", "dlt", "ransac"):
        body = dict(triangulate, options={**triangulate.get("options", {}), "method": method})
        out.append((f"triangulate {method}", "POST", "/v1/triangulate", json.dumps(body).encode(), "application/json"))
    for method in ("mle", "upose3d"):
        options = {**triangulate.get("options", {}), "method": method, "acceleration_sd": 3.0}
        body = json.dumps(dict(triangulate, options=options)).encode()
        out.append((f"triangulate {method} temporal", "POST", "/v1/triangulate", body, "application/json"))
    calib = (FIXTURES / "calib/s00_Calib_qualisys.toml").read_bytes()
    out.append(("rig put", "PUT", "/v1/rigs/s00?format=pose2sim", calib, "application/toml"))
    views = [
        {"camera": f"cam_0{c}", "image": base64.b64encode((FIXTURES / f"blazepose/cam0{c}_f050.jpg").read_bytes()).decode()}
        for c in (1, 2, 3, 4)
    ]
    poses = {"rig": "s00", "frames": [{"views": views}], "options": {"return_2d": True}}
    out.append(("poses json", "POST", "/v1/poses", json.dumps(poses).encode(), "application/json"))
    boundary = "upose3dcompare"
    metadata = {"rig": "s00", "frames": [{"views": [{"camera": f"cam_0{c}"} for c in (1, 2, 3, 4)]}], "options": {"return_2d": True}}
    parts = [(b"metadata", json.dumps(metadata).encode(), b"application/json")]
    parts += [(f"0:cam_0{c}".encode(), (FIXTURES / f"blazepose/cam0{c}_f050.jpg").read_bytes(), b"image/jpeg") for c in (1, 2, 3, 4)]
    form = b"".join(
        b"--" + boundary.encode() + b"\r\nContent-Disposition: form-data; name=\"" + name + b"\"\r\nContent-Type: " + kind + b"\r\n\r\n" + data + b"\r\n"
        for name, data, kind in parts
    ) + b"--" + boundary.encode() + b"--\r\n"
    out.append(("poses multipart", "POST", "/v1/poses", form, f"multipart/form-data; boundary={boundary}"))
    bad = dict(triangulate, options={"method": "ransac", "ransac_threshold_px": -1})
    out.append(("triangulate invalid", "POST", "/v1/triangulate", json.dumps(bad).encode(), "application/json"))
    return out


def main() -> int:
    old_binary, new_binary = sys.argv[1:3]
    failures = 0
    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        servers = [start(old_binary, 18291, a), start(new_binary, 18292, b)]
        try:
            for name, method, path, body, content_type in requests():
                (s1, r1), (s2, r2) = (call(p, method, path, body, content_type) for p in (18291, 18292))
                same = s1 == s2 and TIMING.sub(b"", r1) == TIMING.sub(b"", r2)
                failures += not same
                print(f"{'same' if same else 'DIFFERENT'}: {name}: {s1} / {s2}, {len(r1)} / {len(r2)} bytes")
        finally:
            for server in servers:
                server.kill()
    print(f"{failures} of {len(requests())} responses differ")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
