"""The router configuration: deploy/router.conf.template filled in for
`make cluster` (replicas on loopback ports) or for Kubernetes (StatefulSet pods
by DNS name), so both run the same nginx rules.

    python deploy/router.py k8s     rewrite deploy/k8s/router.conf (run it after editing the
                                    template, the namespace in kustomization.yaml, or the
                                    StatefulSet, Service or HorizontalPodAutoscaler; a test
                                    fails while the file is out of date)
    python deploy/router.py local 127.0.0.1:8080 127.0.0.1:8001 127.0.0.1:8002 ...
                                    print the configuration for a router and its replicas
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

DEPLOY = Path(__file__).resolve().parent
TEMPLATE = DEPLOY / "router.conf.template"
K8S = DEPLOY / "k8s"
K8S_CONF = K8S / "router.conf"
K8S_ROUTER_PORT = 8080
CLUSTER_DOMAIN = "cluster.local"
K8S_RESOLVER = f"kube-dns.kube-system.svc.{CLUSTER_DOMAIN} valid=10s"
# How long a replica that refused a connection (or timed out) stays out of the
# ring; after it, the next request for one of its volumes tries it again.
FAIL_TIMEOUT_S = 5
SERVER_PARAMS = f"max_fails=1 fail_timeout={FAIL_TIMEOUT_S}s"
# `make cluster`: the router connects to the replicas from this loopback address, the one address
# whose X-Forwarded-For they trust (VOXLIGHT_TRUSTED_PROXIES), so a client on 127.0.0.1 that talks
# to a replica directly cannot name its own address.
LOCAL_ROUTER_SOURCE = "127.0.0.2"
# Kubernetes: the Ingress controller in front of the router is the edge; its pods' network is trusted
# to name the client (nginx's realip: $remote_addr becomes the address the Ingress saw).
K8S_INGRESS_NETWORK = "10.0.0.0/8"


def volume_id_regex() -> str:
    """The service's volume id pattern without its anchors (one definition: service/store.py)."""
    from voxlight.service.store import ID_PATTERN

    return ID_PATTERN.removeprefix("^").removesuffix("$")


def render(*, listen: str, servers: list[str], settings, resolver: str | None = None,
           source: str | None = None, edge: str | None = None) -> str:
    """The template filled in; `servers` are nginx `server` arguments, `settings` the replicas';
    `source`: the address the router connects to the replicas from (proxy_bind); `edge`: the
    network of a proxy in front of the router whose X-Forwarded-For names the client (none: the
    router is the edge)."""
    values = {
        "LISTEN": listen,
        "MAX_BODY_BYTES": str(settings.max_request_bytes),
        "MAX_UPLOAD_BYTES": str(settings.max_upload_bytes),
        "MAX_JSON_BYTES": str(settings.max_body_bytes),
        "SERVERS": "\n".join(f"    server {s};" for s in servers),
        "RESOLVER": f"resolver {resolver};" if resolver else "# (no resolver: the replicas are addresses)",
        "VOLUME_ID": volume_id_regex(),
        "PROXY_BIND": f"    proxy_bind {source};" if source else
                      "    # (no proxy_bind: the replicas trust the router pods' network)",
        "REAL_IP": (f"    set_real_ip_from {edge};\n    real_ip_header X-Forwarded-For;\n    real_ip_recursive on;"
                    if edge else "    # (no set_real_ip_from: the router is the edge, $remote_addr the client)"),
    }
    text = TEMPLATE.read_text(encoding="utf-8")
    unknown = set(re.findall(r"@([A-Z_]+)@", text)) - values.keys()
    if unknown:
        raise ValueError(f"{TEMPLATE.name} uses unknown placeholders: {sorted(unknown)}")
    head = f"# Generated from deploy/{TEMPLATE.name} by deploy/router.py: edit the template, not this.\n"
    return head + re.sub(r"@([A-Z_]+)@", lambda m: values[m.group(1)], text)


def local_config(listen: str, replicas: list[str]) -> str:
    """`make cluster`: replicas are host:port addresses, their settings VOXLIGHT_* here."""
    from voxlight.service.settings import Settings

    return render(listen=listen, servers=[f"{r} {SERVER_PARAMS}" for r in replicas], settings=Settings(),
                  source=LOCAL_ROUTER_SOURCE)


def _k8s_docs() -> tuple[str, list[dict]]:
    """The namespace and every object of the kustomization's resources."""
    import yaml

    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text(encoding="utf-8"))
    docs = [d for f in kustomization["resources"]
            for d in yaml.safe_load_all((K8S / f).read_text(encoding="utf-8")) if d]
    return kustomization["namespace"], docs


def k8s_replicas() -> list[str]:
    """DNS names of every StatefulSet pod the autoscaler may create, from the manifests.

    Pods that do not exist, or are not ready (the headless Service publishes
    ready pods only), do not resolve, and nginx leaves them out of the ring.
    """
    namespace, docs = _k8s_docs()
    sts = next(d for d in docs if d["kind"] == "StatefulSet")
    hpa = next(d for d in docs if d["kind"] == "HorizontalPodAutoscaler"
               and d["spec"]["scaleTargetRef"]["name"] == sts["metadata"]["name"])
    port = next(p["containerPort"] for p in sts["spec"]["template"]["spec"]["containers"][0]["ports"]
                if p["name"] == "http")
    name, service = sts["metadata"]["name"], sts["spec"]["serviceName"]
    return [f"{name}-{i}.{service}.{namespace}.svc.{CLUSTER_DOMAIN}:{port}"
            for i in range(hpa["spec"]["maxReplicas"])]


def k8s_settings():
    """The replicas' upload limit as the StatefulSet sets it (not this machine's VOXLIGHT_*)."""
    from voxlight.service.settings import Settings

    _, docs = _k8s_docs()
    sts = next(d for d in docs if d["kind"] == "StatefulSet")
    env = {e["name"]: e.get("value") for e in sts["spec"]["template"]["spec"]["containers"][0].get("env", [])}
    upload = env.get("VOXLIGHT_MAX_UPLOAD_BYTES") or Settings.model_fields["max_upload_bytes"].default
    return Settings.model_construct(max_upload_bytes=int(upload))


def k8s_config() -> str:
    # `resolve` (nginx >= 1.27.3) follows the pods' addresses as they come and go.
    return render(listen=str(K8S_ROUTER_PORT), resolver=K8S_RESOLVER, settings=k8s_settings(),
                  edge=K8S_INGRESS_NETWORK,
                  servers=[f"{r} resolve {SERVER_PARAMS}" for r in k8s_replicas()])


def main(argv: list[str]) -> int:
    if argv[:1] == ["k8s"] and len(argv) == 1:
        K8S_CONF.write_text(k8s_config(), encoding="utf-8")
        print(f"wrote {K8S_CONF.relative_to(DEPLOY.parent)}")
        return 0
    if argv[:1] == ["local"] and len(argv) >= 3:
        sys.stdout.write(local_config(argv[1], argv[2:]))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
