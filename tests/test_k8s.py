"""The Kubernetes manifests in deploy/k8s, rendered and validated offline.

The kustomization is rendered here (the few kustomize features it uses:
namespace, resources, configMapGenerator with a content-hash name suffix,
images); where a `kustomize` or `kubectl` binary exists the test checks that it
renders the same objects (up to the suffix).  Every object is validated against the Kubernetes OpenAPI
schemas bundled in kubernetes-validate (strict: unknown fields fail), for the
oldest and newest versions it carries that voxlight supports.

You should see: the replicas as a StatefulSet with one GPU each, GPU node
selection and tolerations, probes on /healthz and /readyz, requests and limits
on every container, a ReadWriteMany claim for the store, the headless Service,
the router Deployment running the router.conf that deploy/router.py generates
(up to date, listing every pod the autoscaler may create), an Ingress to it,
disruption budgets, and an autoscaler on a metric the service really exports.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s"
sys.path.insert(0, str(ROOT / "deploy"))
import router  # noqa: E402  (deploy/router.py)

KUBERNETES_VERSIONS = ("1.29.0", "1.35.0")  # oldest and newest supported here
CLUSTER_SCOPED = {"Namespace", "ClusterRole", "ClusterRoleBinding", "PersistentVolume", "StorageClass"}


# --------------------------------------------------------------------------- rendering
def _content_suffix(cm: dict) -> str:
    """A name suffix that changes with the content, as kustomize's does (kustomize's own
    hash is not reproduced: the comparison with a kustomize binary ignores the suffix)."""
    return hashlib.sha256(json.dumps(cm["data"], sort_keys=True).encode()).hexdigest()[:10]


def _pod_specs(doc: dict):
    spec = doc.get("spec", {})
    if "template" in spec:
        yield spec["template"]["spec"]


def render_kustomization(root: Path = K8S) -> list[dict]:
    k = yaml.safe_load((root / "kustomization.yaml").read_text())
    known = {"apiVersion", "kind", "namespace", "resources", "configMapGenerator", "images"}
    assert set(k) <= known, f"kustomization uses {set(k) - known}: teach render_kustomization"
    docs = [d for f in k["resources"] for d in yaml.safe_load_all((root / f).read_text()) if d]
    renamed = {}
    for g in k.get("configMapGenerator", []):
        assert set(g) <= {"name", "files"}, g
        cm = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": g["name"]},
              "data": {Path(f).name: (root / f).read_text() for f in g["files"]}}
        renamed[g["name"]] = f"{g['name']}-{_content_suffix(cm)}"
        cm["metadata"]["name"] = renamed[g["name"]]
        docs.append(cm)
    images = {i["name"]: i for i in k.get("images", [])}
    for d in docs:
        if "namespace" in k and d["kind"] not in CLUSTER_SCOPED:
            d["metadata"]["namespace"] = k["namespace"]
        for pod in _pod_specs(d):
            for v in pod.get("volumes", []):
                if "configMap" in v and v["configMap"]["name"] in renamed:
                    v["configMap"]["name"] = renamed[v["configMap"]["name"]]
            for c in pod.get("containers", []) + pod.get("initContainers", []):
                name, _, tag = c["image"].partition(":")
                if name in images:
                    i = images[name]
                    c["image"] = f"{i.get('newName', name)}:{i.get('newTag', tag or 'latest')}"
    return docs


def _key(d: dict) -> tuple:
    return d["kind"], d["metadata"]["name"]


@pytest.fixture(scope="module")
def objects() -> dict[tuple, dict]:
    docs = render_kustomization()
    by_key = {_key(d): d for d in docs}
    assert len(by_key) == len(docs), "two objects share a kind and name"
    return by_key


def test_render_matches_kustomize(objects):
    """Where a kustomize binary is at hand, it renders exactly these objects."""
    if shutil.which("kustomize"):
        cmd = ["kustomize", "build", str(K8S)]
    elif shutil.which("kubectl"):
        cmd = ["kubectl", "kustomize", str(K8S)]
    else:
        pytest.skip("neither kustomize nor kubectl is installed: the rendering here stands alone")
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    def unsuffixed(docs):  # generated names end in a content hash; kustomize's differs from ours
        text = re.sub(r"(voxlight-router)-[a-z0-9]{10}\b", r"\1-HASH", json.dumps(docs, sort_keys=True))
        return {_key(d): d for d in json.loads(text)}

    theirs = [d for d in yaml.safe_load_all(out.stdout) if d]
    assert unsuffixed(theirs) == unsuffixed(list(objects.values()))


@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_every_object_validates(objects, version):
    import kubernetes_validate

    for key, d in objects.items():
        try:
            kubernetes_validate.validate(d, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            pytest.fail(f"{key} is not valid Kubernetes {version}: {exc.message} at {list(exc.path)}")


# --------------------------------------------------------------------------- content
def _container(d: dict, name: str | None = None) -> dict:
    containers = d["spec"]["template"]["spec"]["containers"]
    return containers[0] if name is None else next(c for c in containers if c["name"] == name)


def test_replicas_one_gpu_each_with_probes(objects):
    sts = objects[("StatefulSet", "voxlight")]
    pod = sts["spec"]["template"]["spec"]
    c = _container(sts, "voxlight")
    assert c["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert c["resources"]["requests"]["nvidia.com/gpu"] == 1
    assert any("nvidia.com/gpu" in k for k in pod["nodeSelector"])
    assert any(t["key"] == "nvidia.com/gpu" for t in pod["tolerations"])
    port = next(p for p in c["ports"] if p["name"] == "http")
    assert c["readinessProbe"]["httpGet"] == {"path": "/readyz", "port": "http"}
    assert c["livenessProbe"]["httpGet"] == {"path": "/healthz", "port": "http"}
    assert c["startupProbe"]["httpGet"]["path"] == "/healthz"
    env = {e["name"]: e for e in c["env"]}
    assert env["VOXLIGHT_REPLICA"]["value"] == f"$(POD_IP):{port['containerPort']}"
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    assert c["image"] == "registry.example.org/voxlight:nvidia"
    assert "replicas" not in sts["spec"], "the autoscaler owns the replica count"


def test_settings_in_the_manifest_exist(objects):
    """A misspelt VOXLIGHT_* variable would be ignored silently by the service."""
    from voxlight.service.settings import Settings

    c = _container(objects[("StatefulSet", "voxlight")], "voxlight")
    for e in c["env"]:
        if e["name"].startswith("VOXLIGHT_"):
            assert e["name"].removeprefix("VOXLIGHT_").lower() in Settings.model_fields, e["name"]


def test_every_container_has_requests_and_limits(objects):
    for key, d in objects.items():
        for pod in _pod_specs(d):
            for c in pod["containers"]:
                assert {"cpu", "memory"} <= set(c["resources"]["requests"]), (key, c["name"])
                assert "memory" in c["resources"]["limits"], (key, c["name"])


def test_shared_store_and_services(objects):
    sts = objects[("StatefulSet", "voxlight")]
    claim = next(v["persistentVolumeClaim"]["claimName"] for v in sts["spec"]["template"]["spec"]["volumes"]
                 if "persistentVolumeClaim" in v)
    pvc = objects[("PersistentVolumeClaim", claim)]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"]
    assert "volumeClaimTemplates" not in sts["spec"], "one store for all replicas, not one each"
    headless = objects[("Service", sts["spec"]["serviceName"])]
    assert headless["spec"]["clusterIP"] == "None"
    assert headless["spec"]["selector"] == sts["spec"]["selector"]["matchLabels"]
    assert not headless["spec"].get("publishNotReadyAddresses"), "not-ready pods must not join the ring"


def test_router_runs_the_generated_configuration(objects):
    assert (K8S / "router.conf").read_text() == router.k8s_config(), \
        "deploy/k8s/router.conf is out of date: python deploy/router.py k8s"
    dep = objects[("Deployment", "voxlight-router")]
    conf_volume = next(v for v in dep["spec"]["template"]["spec"]["volumes"] if "configMap" in v)
    cm = objects[("ConfigMap", conf_volume["configMap"]["name"])]
    mount = next(m for m in _container(dep)["volumeMounts"] if m["name"] == conf_volume["name"])
    assert mount["mountPath"] == "/etc/nginx/conf.d"
    text = cm["data"]["router.conf"]
    assert text == router.k8s_config()
    # every pod the autoscaler may create, by its DNS name in this namespace
    hpa = objects[("HorizontalPodAutoscaler", "voxlight")]
    ns = objects[("StatefulSet", "voxlight")]["metadata"]["namespace"]
    servers = re.findall(r"^    server (\S+) ", text, re.M)
    assert servers == [f"voxlight-{i}.voxlight.{ns}.svc.cluster.local:8000"
                       for i in range(hpa["spec"]["maxReplicas"])]
    assert "hash $voxlight_key consistent;" in text and "proxy_next_upstream error timeout;" in text
    # the template the local cluster runs, differing only where it must
    local = router.local_config("127.0.0.1:8080", ["127.0.0.1:8001"])
    differing = {line for line in set(text.splitlines()) ^ set(local.splitlines())}
    assert all(line.strip().startswith(("server ", "listen ", "resolver ", "client_max_body_size",
                                        "return 413", "# (no resolver", "proxy_bind ",
                                        "# (no proxy_bind", "set_real_ip_from ", "real_ip_",
                                        "# (no set_real_ip_from"))
               for line in differing), differing
    version = _container(dep)["image"].rsplit(":", 1)[1].split("-")[0]
    assert tuple(int(x) for x in version.split(".")) >= (1, 27), "`resolve` needs nginx >= 1.27.3"


def test_ingress_reaches_the_router(objects):
    ing = objects[("Ingress", "voxlight")]
    backend = ing["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"]
    svc = objects[("Service", backend["name"])]
    assert svc["spec"]["selector"] == {"app": "voxlight-router"}
    assert ing["metadata"]["annotations"]["nginx.ingress.kubernetes.io/proxy-body-size"] == "0"


def test_disruption_budgets(objects):
    for name, labels in (("voxlight", {"app": "voxlight"}), ("voxlight-router", {"app": "voxlight-router"})):
        pdb = objects[("PodDisruptionBudget", name)]
        assert pdb["spec"]["selector"]["matchLabels"] == labels


def test_autoscaler_on_an_exported_metric(objects):
    """The HPA scales the StatefulSet on voxlight_queue_depth, which /metrics exports and
    the prometheus-adapter rule serves."""
    from voxlight.service.metrics import Metrics

    hpa = objects[("HorizontalPodAutoscaler", "voxlight")]
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "StatefulSet", "name": "voxlight"}
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    name = metric["pods"]["metric"]["name"]
    assert metric["type"] == "Pods" and name == "voxlight_queue_depth"
    assert f"# TYPE {name} gauge" in Metrics().render().decode()
    values = yaml.safe_load((K8S / "prometheus-adapter-values.yaml").read_text())
    (rule,) = values["rules"]["custom"]
    assert rule["seriesQuery"].startswith(name + "{") and rule["name"]["as"] == name


def test_operations_section_names_every_setting_and_metric():
    """deploy/README.md documents every metric the service has, and every setting through the
    settings reference (docs/settings.md, generated from Settings: tests/test_settings.py)."""
    from voxlight.service.metrics import Metrics
    from voxlight.service.settings import Settings

    text = (ROOT / "deploy" / "README.md").read_text()
    assert "docs/settings.md" in text
    reference = (ROOT / "docs" / "settings.md").read_text()
    for name in Settings.model_fields:
        assert f"`VOXLIGHT_{name.upper()}`" in reference, name
    for line in Metrics().render().decode().splitlines():
        if line.startswith("# TYPE "):
            assert f"`{line.split()[2]}`" in text, line
