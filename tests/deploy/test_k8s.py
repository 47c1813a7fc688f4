"""deploy/k8s/: the Kubernetes manifests validate against a pinned Kubernetes version's schemas
(``kubernetes-validate``, strict: unknown fields fail) and agree with each other and the server.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from service.settings import Settings

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
KUBERNETES_VERSION = "1.31.0"  # the pinned API version the manifests are checked against
PRESTOP_DELAY_S = 5


def load(path: Path) -> list[dict[str, Any]]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def resources(folder: Path = K8S) -> dict[str, dict[str, Any]]:
    """``kind -> resource`` of the manifests directly in ``folder``."""
    found = {}
    for path in sorted(folder.glob("*.yaml")):
        for doc in load(path):
            assert doc["kind"] not in found, f"two {doc['kind']} in {folder}"
            found[doc["kind"]] = doc
    return found


MANIFESTS = sorted(K8S.rglob("*.yaml"))


@pytest.mark.parametrize("path", MANIFESTS, ids=[str(p.relative_to(K8S)) for p in MANIFESTS])
def test_manifest_validates_against_kubernetes(path: Path) -> None:
    for doc in load(path):
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def test_validation_rejects_a_broken_manifest() -> None:
    """Twin: a misspelt field and a wrong type do fail (the check above is not vacuous)."""
    deployment = resources()["Deployment"]
    typo = yaml.safe_load(yaml.safe_dump(deployment))
    typo["spec"]["template"]["spec"]["terminationGracePeriod"] = 75
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(typo, KUBERNETES_VERSION, strict=True)
    wrong = yaml.safe_load(yaml.safe_dump(deployment))
    wrong["spec"]["replicas"] = "two"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(wrong, KUBERNETES_VERSION, strict=True)


def container(deployment: dict[str, Any]) -> dict[str, Any]:
    (only,) = deployment["spec"]["template"]["spec"]["containers"]
    return only


@pytest.mark.parametrize("folder", [K8S, K8S / "gpu"], ids=["cpu", "gpu"])
def test_deployment_probes_drain_and_security(folder: Path) -> None:
    deployment = resources(folder)["Deployment"]
    pod = deployment["spec"]["template"]["spec"]
    main = container(deployment)
    assert main["livenessProbe"]["httpGet"]["path"] == "/health/live"
    assert main["readinessProbe"]["httpGet"]["path"] == "/health/ready"
    assert main["ports"] == [{"name": "http", "containerPort": 8000}]
    assert {"cpu", "memory"} <= set(main["resources"]["requests"])
    # The grace period covers the preStop delay, uvicorn's wait and the worker's drain.
    settings = resources()["ConfigMap"]["data"]
    drain = Settings(drain_timeout_s=settings["LLMI3D_DRAIN_TIMEOUT_S"]).drain_timeout_s
    assert pod["terminationGracePeriodSeconds"] > PRESTOP_DELAY_S + 2 * drain
    pre_stop = " ".join(main["lifecycle"]["preStop"]["exec"]["command"])
    assert f"time.sleep({PRESTOP_DELAY_S})" in pre_stop and "os.kill(1, signal.SIGTERM)" in pre_stop
    # The image's user, a read-only root and a writable /tmp (as `docker run --read-only`).
    assert pod["securityContext"]["runAsUser"] == 10001 and pod["securityContext"]["runAsNonRoot"]
    assert main["securityContext"]["readOnlyRootFilesystem"] is True
    assert main["securityContext"]["allowPrivilegeEscalation"] is False
    mounts = {m["mountPath"]: m["name"] for m in main["volumeMounts"]}
    assert "emptyDir" in {v["name"]: v for v in pod["volumes"]}[mounts["/tmp"]]
    sources = [next(iter(s.values()))["name"] for s in main["envFrom"]]
    assert sources == ["llmi3d-settings", "llmi3d-api-keys"]


def test_gpu_variant_asks_for_a_gpu_and_runs_on_cuda() -> None:
    cpu, gpu = resources()["Deployment"], resources(K8S / "gpu")["Deployment"]
    assert gpu["metadata"]["name"] == cpu["metadata"]["name"]  # replaces it: HPA/PDB/Service apply
    assert container(gpu)["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert "nvidia.com/gpu" not in container(cpu)["resources"].get("limits", {})
    assert {"name": "LLMI3D_DEVICE", "value": "cuda"} in container(gpu)["env"]
    tolerations = gpu["spec"]["template"]["spec"]["tolerations"]
    assert any(t["key"] == "nvidia.com/gpu" for t in tolerations)


def test_settings_and_keys_are_real_settings() -> None:
    found = resources()
    config, secret = found["ConfigMap"]["data"], found["Secret"]["stringData"]
    fields = {f"LLMI3D_{name.upper()}" for name in Settings.model_fields}
    assert set(config) <= fields and set(secret) == {"LLMI3D_API_KEYS"}
    assert "LLMI3D_API_KEYS" not in config  # keys only in the Secret
    Settings(**{k.removeprefix("LLMI3D_").lower(): v for k, v in config.items()})  # valid values


def test_service_hpa_and_pdb_select_the_deployment() -> None:
    found = resources()
    deployment, service = found["Deployment"], found["Service"]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert service["spec"]["selector"].items() <= labels.items()
    assert service["spec"]["ports"][0]["targetPort"] == "http"
    assert found["PodDisruptionBudget"]["spec"]["selector"]["matchLabels"].items() <= labels.items()
    target = found["HorizontalPodAutoscaler"]["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", deployment["metadata"]["name"])
    hpa = found["HorizontalPodAutoscaler"]["spec"]
    assert hpa["minReplicas"] >= 2 and hpa["maxReplicas"] > hpa["minReplicas"]
    pods_metrics = [m["pods"]["metric"]["name"] for m in hpa["metrics"] if m["type"] == "Pods"]
    exported = (REPO / "service" / "metrics.py").read_text()
    assert pods_metrics and all(re.search(f'"{name}"', exported) for name in pods_metrics)
