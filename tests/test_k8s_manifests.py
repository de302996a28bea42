"""The Kubernetes manifests (deploy/k8s) against the API schemas and the deployment's rules.

Schemas: ``kubernetes-validate`` (dev lock) bundles the OpenAPI schemas of each Kubernetes
release, so this runs offline; strict mode rejects unknown fields (a misspelt probe would
otherwise be dropped silently by the API server). The rules are those docker-compose.yml
follows too: probes, resource requests and limits, non-root, no secret in a file, the drain
time of the planning workers.
"""

from __future__ import annotations

import copy
import functools
import re
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
K8S = REPO / "deploy" / "k8s"
KUBERNETES_VERSIONS = ("1.30.0",)  # the oldest release the manifests are meant for
IMAGE_UID = 10001  # Dockerfile: useradd --uid 10001 capstan
SECRETISH = re.compile(r"PASSWORD|SECRET|TOKEN|API_KEY", re.IGNORECASE)


@functools.cache
def _docs() -> list[tuple[str, dict[str, Any]]]:
    """Parsed once per session (the tests only read them; one copies before changing it)."""
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    out = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name == "kustomization.yaml":
            continue
        out += [(path.name, d) for d in yaml.load_all(path.read_text(), Loader=loader) if d]
    return out


def _by_kind(kind: str) -> dict[str, dict[str, Any]]:
    return {d["metadata"]["name"]: d for _, d in _docs() if d["kind"] == kind}


def _pod_spec(doc: dict[str, Any]) -> dict[str, Any]:
    spec: dict[str, Any] = doc["spec"]["template"]["spec"]
    return spec


def _workloads() -> dict[str, dict[str, Any]]:
    return {**_by_kind("Deployment"), **_by_kind("StatefulSet")}


@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_every_manifest_is_valid_against_the_kubernetes_schemas(version: str) -> None:
    docs = _docs()
    assert len(docs) >= 10
    for name, doc in docs:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            pytest.fail(f"{name}: {doc['kind']} {doc['metadata']['name']}: {exc.message}")


def test_the_validator_rejects_a_misspelt_field() -> None:
    deployment = copy.deepcopy(_by_kind("Deployment")["capstan-api"])
    container = _pod_spec(deployment)["containers"][0]
    container["livenesProbe"] = container.pop("livenessProbe")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, KUBERNETES_VERSIONS[-1], strict=True)


def test_the_kustomization_applies_every_manifest_and_nothing_else() -> None:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    listed = sorted(kustomization["resources"])
    present = sorted(p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")
    assert listed == present
    assert kustomization["namespace"] == "capstan"


def test_the_apis_have_liveness_and_readiness_probes_on_their_own_ports() -> None:
    deployments = _by_kind("Deployment")
    services = _by_kind("Service")
    for name, port in (("capstan-api", 8000), ("capstan-fitting", 8001)):
        (container,) = _pod_spec(deployments[name])["containers"]
        assert container["livenessProbe"]["httpGet"]["path"] == "/livez"
        assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
        assert container["ports"] == [{"name": "http", "containerPort": port}]
        assert str(port) in container["command"]
        assert services[name]["spec"]["ports"][0]["port"] == port
        assert (
            services[name]["spec"]["selector"]
            == deployments[name]["spec"]["selector"]["matchLabels"]
        )


def test_every_container_has_resources_and_runs_as_non_root() -> None:
    for name, doc in _workloads().items():
        pod = _pod_spec(doc)
        assert pod["securityContext"]["runAsNonRoot"] is True, name
        assert pod["securityContext"]["runAsUser"] != 0, name
        if name != "capstan-redis":
            assert pod["securityContext"]["runAsUser"] == IMAGE_UID, name
        assert pod["automountServiceAccountToken"] is False, name
        for c in pod["containers"]:
            for part in ("requests", "limits"):
                assert set(c["resources"][part]) == {"cpu", "memory"}, (name, part)
            sc = c["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False, name
            assert sc["capabilities"]["drop"] == ["ALL"], name
            assert sc["readOnlyRootFilesystem"] is True, name


def test_no_secret_is_written_in_a_manifest() -> None:
    kinds = {d["kind"] for _, d in _docs()}
    assert "Secret" not in kinds
    config = _by_kind("ConfigMap")["capstan-config"]["data"]
    assert not [k for k in config if SECRETISH.search(k)]
    assert not [k for k in config if k == "REDIS_URL"]
    for name, doc in _workloads().items():
        for c in _pod_spec(doc)["containers"]:
            env = c.get("env", [])
            defined: list[str] = []
            for var in env:
                if SECRETISH.search(var["name"]) or var["name"] == "REDISCLI_AUTH":
                    assert "value" not in var, (name, var["name"])
                    assert var["valueFrom"]["secretKeyRef"]["name"] == "capstan-redis"
                for ref in re.findall(r"\$\(([A-Z_]+)\)", var.get("value", "")):
                    # Kubernetes expands $(VAR) only from variables defined before it
                    assert ref in defined, (name, var["name"], ref)
                defined.append(var["name"])
            if name != "capstan-redis":
                url = next(v["value"] for v in env if v["name"] == "REDIS_URL")
                assert url == "redis://:$(CAPSTAN_REDIS_PASSWORD)@capstan-redis:6379/0"


def test_redis_keeps_its_aof_on_a_claim_and_requires_the_password() -> None:
    redis = _by_kind("StatefulSet")["capstan-redis"]
    (container,) = _pod_spec(redis)["containers"]
    args = container["args"]
    option = {args[i]: args[i + 1] for i in range(1, len(args) - 1, 2)}
    assert option["--appendonly"] == "yes"
    assert option["--appendfsync"] == "everysec"
    assert option["--maxmemory-policy"] == "noeviction"
    assert option["--requirepass"] == "$(REDIS_PASSWORD)"
    (claim,) = redis["spec"]["volumeClaimTemplates"]
    mount = next(m for m in container["volumeMounts"] if m["name"] == claim["metadata"]["name"])
    assert mount["mountPath"] == option["--dir"] == "/data"
    service = _by_kind("Service")["capstan-redis"]
    assert (
        redis["spec"]["serviceName"] == "capstan-redis" and service["spec"]["clusterIP"] == "None"
    )


def _seconds(duration: str) -> int:
    assert duration.endswith("s")
    return int(duration[:-1])


def test_the_workers_drain_as_in_compose_and_the_planning_workers_scale() -> None:
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())["services"]
    deployments = _by_kind("Deployment")
    for queue in ("planning", "fitting"):
        worker = deployments[f"capstan-worker-{queue}"]
        pod = _pod_spec(worker)
        (container,) = pod["containers"]
        assert pod["terminationGracePeriodSeconds"] == _seconds(
            compose[f"worker-{queue}"]["stop_grace_period"]
        )
        command = container["command"]
        assert command[command.index("-Q") + 1] == queue
        probe = container["readinessProbe"]["exec"]["command"]
        assert probe == ["python", "-m", "worker.healthcheck", queue]
        assert "livenessProbe" not in container  # a Redis outage must not restart workers
    assert _pod_spec(deployments["capstan-worker-planning"])["terminationGracePeriodSeconds"] == 120
    (hpa,) = _by_kind("HorizontalPodAutoscaler").values()
    target = hpa["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", "capstan-worker-planning")
    assert 1 <= hpa["spec"]["minReplicas"] < hpa["spec"]["maxReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu"
