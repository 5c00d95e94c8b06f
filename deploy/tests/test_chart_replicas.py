"""The rendered chart run for real: two `upose3d serve` processes started with
exactly the arguments and environment the chart's StatefulSet gives its pods
(the pod name from the downward API, the PostgreSQL URL from the Secret), on the
test PostgreSQL that scripts/test.sh starts. Only what the image's filesystem
provides differs: the models folder (the test fixtures), the ONNX Runtime path,
the data folder and the ports (two pods share this machine). Then the probes'
paths answer, a rig written on one pod is read on the other, and a session
created on one is answered 421 by the other, naming its pod."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import helm_python as helm
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
CHART = REPO / "deploy" / "helm" / "upose3d"
BINARY = REPO / "target" / "debug" / "upose3d"
RELEASE = "studio"
SECRET = "upose3d-postgres"
START_TIMEOUT_S = 60.0


def required() -> bool:
    return os.environ.get("UPOSE3D_REQUIRE_SERVICES") == "1"


def admin_url() -> str:
    url = os.environ.get("UPOSE3D_TEST_POSTGRES_URL", "")
    if not url or not BINARY.exists():
        if required():
            pytest.fail("UPOSE3D_REQUIRE_SERVICES=1 but no test PostgreSQL or no target/debug/upose3d")
        pytest.skip("needs scripts/test.sh: the test PostgreSQL and target/debug/upose3d")
    return url


def statefulset_container() -> dict:
    chart = helm.Chart.load(CHART)
    manifests = chart.render({"rigStore": {"existingSecret": SECRET}}, name=RELEASE, namespace="mocap")
    documents = [d for text in manifests.values() for d in yaml.safe_load_all(text) if d]
    (statefulset,) = [d for d in documents if d["kind"] == "StatefulSet"]
    (container,) = statefulset["spec"]["template"]["spec"]["containers"]
    return statefulset["metadata"]["name"], container


def pod_environment(container: dict, pod: str, secrets: dict) -> dict:
    """The container's environment as the kubelet would resolve it for `pod`."""
    env = {}
    for item in container["env"]:
        if "value" in item:
            env[item["name"]] = item["value"]
            continue
        source = item["valueFrom"]
        if "fieldRef" in source:
            assert source["fieldRef"]["fieldPath"] == "metadata.name", source
            env[item["name"]] = pod
        elif "secretKeyRef" in source:
            ref = source["secretKeyRef"]
            env[item["name"]] = secrets[(ref["name"], ref["key"])]
        else:
            raise AssertionError(f"unresolved environment source {source}")
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(method: str, url: str, body: dict | None = None) -> tuple[int, dict]:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers={"content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def wait_status(url: str, status: int) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        try:
            if request("GET", url)[0] == status:
                return
        except OSError:
            pass
        assert time.monotonic() < deadline, f"{url} never answered {status}"
        time.sleep(0.1)


def psql(url: str, sql: str) -> None:
    subprocess.run(["psql", url, "-v", "ON_ERROR_STOP=1", "-qc", sql], check=True, capture_output=True)


def ring_cameras(count: int) -> list[dict]:
    import math

    return [
        {
            "name": f"cam{i:02}",
            "width": 1920,
            "height": 1080,
            "K": [[1100.0, 0.0, 960.0], [0.0, 1100.0, 540.0], [0.0, 0.0, 1.0]],
            "rvec": [0.0, i * 2 * math.pi / count, 0.0],
            "t": [0.0, 0.0, 4000.0],
            "units": "mm",
        }
        for i in range(count)
    ]


@pytest.fixture
def database():
    admin = admin_url()
    name = f"upose3d_chart_{uuid.uuid4().hex[:12]}"
    psql(admin, f"CREATE DATABASE {name}")
    yield admin.rsplit("/", 1)[0] + "/" + name
    psql(admin, f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def test_two_pods_as_the_chart_renders_them_share_rigs_and_route_sessions(database):
    name, container = statefulset_container()
    ort = REPO / "third_party" / "onnxruntime" / "libonnxruntime.so.1.31.1"
    pods, processes, bases = [f"{name}-0", f"{name}-1"], [], []
    with tempfile.TemporaryDirectory() as scratch:
        try:
            for pod in pods:
                env = pod_environment(container, pod, {(SECRET, "url"): database})
                port = free_port()
                # What the image provides that this machine does not, and the ports.
                env.update(
                    UPOSE3D_HOST="127.0.0.1",
                    UPOSE3D_PORT=str(port),
                    UPOSE3D_GRPC_PORT=str(free_port()),
                    UPOSE3D_MODELS=str(REPO / "tests" / "fixtures" / "models"),
                    UPOSE3D_ORT_LIB=str(ort),
                    UPOSE3D_DATA_DIR=str(Path(scratch) / pod),
                    UPOSE3D_POOL_SIZE="1",
                )
                processes.append(
                    subprocess.Popen(
                        [str(BINARY), *container["args"]],
                        env={"PATH": os.environ.get("PATH", ""), **env},
                        cwd=REPO,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
                bases.append(f"http://127.0.0.1:{port}")
            for base in bases:
                wait_status(base + container["livenessProbe"]["httpGet"]["path"], 200)
                wait_status(base + container["readinessProbe"]["httpGet"]["path"], 200)

            status, rig = request("PUT", bases[0] + "/v1/rigs/stage", {"cameras": ring_cameras(3)})
            assert status == 201, rig
            status, read = request("GET", bases[1] + "/v1/rigs/stage")
            assert (status, read["version"]) == (200, 1), read
            assert read["cameras"] == rig["cameras"]

            status, info = request(
                "POST",
                bases[0] + "/v1/sessions",
                {"rig": "stage", "joints": ["a", "b"], "options": {"method": "mle", "lag": 0}},
            )
            assert status == 201, info
            assert info["id"].startswith(pods[0] + "."), info["id"]
            status, body = request("GET", bases[1] + f"/v1/sessions/{info['id']}")
            assert status == 421, body
            assert body["error"]["code"] == "session_elsewhere"
            assert pods[0] in body["error"]["message"]
            assert request("GET", bases[0] + f"/v1/sessions/{info['id']}")[0] == 200
        finally:
            for process in processes:
                process.kill()
                process.wait(timeout=10)
