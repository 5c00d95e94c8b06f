"""The Helm chart (deploy/helm/upose3d), checked offline: Helm's own lint and
render (its Go SDK as a library, no cluster), every rendered manifest validated
against the Kubernetes API schema, and the settings the server depends on."""

from __future__ import annotations

from pathlib import Path

import helm_python as helm
import kubernetes_validate
import pytest
import yaml

CHART = Path(__file__).resolve().parents[1] / "helm" / "upose3d"
# The Kubernetes version the manifests are validated for.
KUBE_VERSION = "1.31.0"

FULL_VALUES = {
    "replicas": 3,
    "rigStore": {"existingSecret": "upose3d-postgres"},
    "apiKeys": {"existingSecret": "upose3d-keys"},
    "autoscaling": {"enabled": True, "minReplicas": 2, "maxReplicas": 6},
    "takeJob": {"enabled": True, "claimName": "takes"},
    "server": {"extraEnv": [{"name": "RUST_LOG", "value": "debug"}]},
}


def render(values: dict | None = None) -> list[dict]:
    chart = helm.Chart.load(CHART)
    manifests = chart.render(values or {}, name="studio", namespace="mocap", is_install=True)
    documents = []
    for path, text in sorted(manifests.items()):
        if not path.endswith((".yaml", ".yml")):
            continue
        documents.extend(d for d in yaml.safe_load_all(text) if d)
    return documents


def by_kind(documents: list[dict], kind: str) -> list[dict]:
    return [d for d in documents if d["kind"] == kind]


def container_env(container: dict) -> dict:
    return {e["name"]: e for e in container.get("env", [])}


def test_the_chart_lints_clean():
    report = helm.lint(CHART, strict=True, kube_version=KUBE_VERSION)
    messages = report.get("messages") or []
    problems = [m for m in messages if str(m.get("severity", "")).lower() not in ("info", "1")]
    assert not problems, report
    assert not report.get("errors"), report


@pytest.mark.parametrize("values", [None, FULL_VALUES], ids=["defaults", "every-option"])
def test_every_rendered_manifest_is_a_valid_kubernetes_object(values):
    documents = render(values)
    assert documents
    for document in documents:
        kubernetes_validate.validate(document, KUBE_VERSION, strict=True)


def test_the_replicas_probe_the_health_routes_and_are_named_for_their_sessions():
    (statefulset,) = by_kind(render(FULL_VALUES), "StatefulSet")
    spec = statefulset["spec"]
    assert "replicas" not in spec, "the HPA owns the count when autoscaling"
    (container,) = spec["template"]["spec"]["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/health/ready"
    assert container["livenessProbe"]["httpGet"]["path"] == "/health/live"
    env = container_env(container)
    assert env["UPOSE3D_REPLICA_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
    store = env["UPOSE3D_RIG_STORE"]["valueFrom"]["secretKeyRef"]
    assert store == {"name": "upose3d-postgres", "key": "url"}
    assert env["UPOSE3D_API_KEYS_FILE"]["value"] == "/etc/upose3d/keys/keys"
    assert env["RUST_LOG"]["value"] == "debug"
    grace = statefulset["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace > int(env["UPOSE3D_SHUTDOWN_GRACE_S"]["value"]), "SIGTERM drains before SIGKILL"
    assert container["securityContext"]["readOnlyRootFilesystem"] is True


def test_defaults_run_two_replicas_without_secrets_or_autoscaling():
    documents = render()
    (statefulset,) = by_kind(documents, "StatefulSet")
    assert statefulset["spec"]["replicas"] == 2
    env = container_env(statefulset["spec"]["template"]["spec"]["containers"][0])
    assert "UPOSE3D_RIG_STORE" not in env and "UPOSE3D_API_KEYS_FILE" not in env
    assert not by_kind(documents, "HorizontalPodAutoscaler")
    assert not by_kind(documents, "Job")
    assert by_kind(documents, "PodDisruptionBudget")[0]["spec"]["maxUnavailable"] == 1
    services = {s["metadata"]["name"]: s for s in by_kind(documents, "Service")}
    assert services["studio-upose3d-replicas"]["spec"]["clusterIP"] == "None"
    assert statefulset["spec"]["serviceName"] == "studio-upose3d-replicas"


def test_the_autoscaler_follows_our_in_flight_gauge():
    (hpa,) = by_kind(render(FULL_VALUES), "HorizontalPodAutoscaler")
    (metric,) = hpa["spec"]["metrics"]
    assert metric["pods"]["metric"]["name"] == "upose3d_requests_in_flight"
    assert hpa["spec"]["scaleTargetRef"]["kind"] == "StatefulSet"


def test_the_take_job_runs_upose3d_run_on_the_claim_and_needs_one():
    (job,) = by_kind(render(FULL_VALUES), "Job")
    pod = job["spec"]["template"]["spec"]
    args = pod["containers"][0]["args"]
    assert args[0] == "run" and "--calibration" in args and "--out" in args
    assert pod["volumes"][0]["persistentVolumeClaim"]["claimName"] == "takes"
    with pytest.raises(Exception, match="claimName"):
        render({"takeJob": {"enabled": True}})
