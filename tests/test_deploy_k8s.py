"""The Kubernetes manifests (deploy/k8s/): schema-valid, and consistent with the service.

Validated with ``kubernetes-validate`` (installed with the test extras; it ships the
Kubernetes JSON schemas, so no network is needed) in strict mode: unknown fields fail too.
"""

from __future__ import annotations

from typing import Any

import pytest
import yaml

from app.config import Settings
from tests.conftest import REPO

K8S = REPO / "deploy" / "k8s"
kubernetes_validate = pytest.importorskip("kubernetes_validate")


def _docs() -> list[dict[str, Any]]:
    docs: list[dict[str, Any]] = []
    for path in sorted(K8S.glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def _by(kind: str, name: str) -> dict[str, Any]:
    return next(d for d in _docs() if d["kind"] == kind and d["metadata"]["name"] == name)


def _env(container: dict[str, Any]) -> dict[str, Any]:
    return {e["name"]: e.get("value", e.get("valueFrom")) for e in container.get("env", [])}


def test_every_manifest_passes_the_kubernetes_schema_strictly() -> None:
    docs = _docs()
    assert {d["kind"] for d in docs} >= {"Deployment", "Service", "HorizontalPodAutoscaler",
                                         "PersistentVolumeClaim"}
    for doc in docs:
        kubernetes_validate.validate(doc, "1.37", strict=True)  # raises when invalid


def test_a_broken_manifest_is_caught() -> None:
    doc = _by("Deployment", "lidarseg")
    broken = {**doc, "spec": {**doc["spec"], "replicas": "two"}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(broken, "1.37", strict=True)


def test_probes_resources_and_the_one_writer() -> None:
    serving = _by("Deployment", "lidarseg")
    admin = _by("Deployment", "lidarseg-admin")
    for dep in (serving, admin):
        (c,) = dep["spec"]["template"]["spec"]["containers"]
        assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
        assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
        assert c["resources"]["limits"]["memory"].endswith("Mi") or \
            c["resources"]["limits"]["memory"].endswith("Gi")
        for name in _env(c):
            if name.startswith("LIDARSEG_") and name not in ("LIDARSEG_SEED_STORE",):
                # Every setting named is a real one (pydantic-settings would ignore a typo).
                assert name.removeprefix("LIDARSEG_").lower() in Settings.model_fields, name
    (sc,) = serving["spec"]["template"]["spec"]["containers"]
    (ac,) = admin["spec"]["template"]["spec"]["containers"]
    # The serving replicas cannot write the store and have no admin token (403 there).
    assert all(m.get("readOnly") for m in sc["volumeMounts"])
    assert "LIDARSEG_ADMIN_TOKEN" not in _env(sc)
    assert "LIDARSEG_ADMIN_TOKEN" in _env(ac)
    assert not any(m.get("readOnly") for m in ac["volumeMounts"])
    assert admin["spec"]["replicas"] == 1 and admin["spec"]["strategy"]["type"] == "Recreate"
    claim = {v["persistentVolumeClaim"]["claimName"]
             for d in (serving, admin) for v in d["spec"]["template"]["spec"]["volumes"]}
    assert claim == {_by("PersistentVolumeClaim", "lidarseg-model-store")["metadata"]["name"]}
    # The grace period outlasts the server's own graceful shutdown.
    grace = serving["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    assert grace > Settings().graceful_shutdown_s
    # Pipeline slots match the CPU request (the container sees all of the node's cores).
    assert int(_env(sc)["LIDARSEG_PIPELINE_SLOTS"]) == int(sc["resources"]["requests"]["cpu"])


def test_the_autoscaler_scales_the_serving_deployment_only() -> None:
    hpa = _by("HorizontalPodAutoscaler", "lidarseg")
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"]) == ("Deployment", "lidarseg")
    assert hpa["spec"]["minReplicas"] >= 2
    for svc in ("lidarseg", "lidarseg-admin"):
        selector = _by("Service", svc)["spec"]["selector"]
        target = _by("Deployment", svc)["spec"]["template"]["metadata"]["labels"]
        assert selector.items() <= target.items()


def test_readme_says_how_to_scale() -> None:
    text = (REPO / "deploy" / "README.md").read_text()
    assert "deploy/k8s" in text and "HorizontalPodAutoscaler" in text
