#!/usr/bin/env bash
# Validates the deployment files offline (no cluster, no network at validation time):
#   1. deploy/k8s/*.yaml against the Kubernetes JSON schemas bundled in the PyPI package
#      kubernetes-validate (strict: unknown fields are errors), for the oldest and newest
#      Kubernetes versions we claim (1.27: gRPC probes are GA; 1.37: the newest bundled);
#   2. cross-references the schemas cannot see: selectors match pod labels, Services select a
#      workload and name ports the pods have, probes and Prometheus annotations name ports the
#      container has, the token Secret is mounted where --token-file points;
#   3. deploy/compose.yaml with `docker compose config -q` (or docker-compose where that is
#      what there is), with the default settings and with PNP_ACTORS=3.
# kubernetes-validate is installed into the project's venv ($PNP_VENV, default
# ~/.cache/pnp/venv) the first time (that needs PyPI once).
#
#   bash deploy/validate-k8s.sh
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PNP_VENV="${PNP_VENV:-${PNP_HOME:-$HOME/.cache/pnp}/venv}"
KV_VERSION="1.37.0"
K8S_VERSIONS=(1.27.0 1.37.0)
log() { printf '[validate] %s\n' "$*" >&2; }

if [ ! -x "$PNP_VENV/bin/python" ]; then
  log "creating virtual environment $PNP_VENV"
  python3 -m venv "$PNP_VENV"
fi
PY="$PNP_VENV/bin/python"
if ! "$PY" -c "import kubernetes_validate, yaml" 2>/dev/null; then
  log "installing kubernetes-validate==$KV_VERSION into $PNP_VENV"
  "$PY" -m pip install --quiet --disable-pip-version-check "kubernetes-validate==$KV_VERSION"
fi

# The manifests (the kustomization is not a Kubernetes resource; kubectl's kustomize reads it).
mapfile -t FILES < <(ls deploy/k8s/*.yaml | grep -v '/kustomization.yaml$')
for v in "${K8S_VERSIONS[@]}"; do
  log "schemas of Kubernetes $v (strict): ${FILES[*]}"
  "$PNP_VENV/bin/kubernetes-validate" --strict --quiet -k "$v" "${FILES[@]}"
done

log "cross-references"
"$PY" - "${FILES[@]}" <<'EOF'
import sys, yaml

docs = []
for f in sys.argv[1:]:
    for d in yaml.safe_load_all(open(f)):
        if d:
            docs.append((f, d))
errors = []
def err(f, d, msg):
    errors.append(f"{f}: {d['kind']}/{d['metadata']['name']}: {msg}")

kust = yaml.safe_load(open("deploy/k8s/kustomization.yaml"))
listed = {"deploy/k8s/" + r for r in kust["resources"]}
for f in set(sys.argv[1:]) - listed - {"deploy/k8s/secret.example.yaml"}:
    errors.append(f"{f}: not listed in kustomization.yaml")
for r in listed - set(sys.argv[1:]):
    errors.append(f"kustomization.yaml lists {r}, which does not exist")

workloads = [(f, d) for f, d in docs if d["kind"] in ("StatefulSet", "Deployment")]
services = {d["metadata"]["name"]: (f, d) for f, d in docs if d["kind"] == "Service"}
secrets = {d["metadata"]["name"] for f, d in docs if d["kind"] == "Secret"}
for f, d in docs:
    if d["kind"] != "Namespace" and d["metadata"].get("namespace") != "pnp":
        err(f, d, "not in namespace pnp")

def secret_file(c, vols, path):
    """Whether `path` is a file of a Secret mounted in container `c`."""
    for m in c.get("volumeMounts", []):
        v = vols.get(m["name"], {}).get("secret")
        if v is None:
            continue
        base = m["mountPath"].rstrip("/") + "/"
        if not path.startswith(base):
            continue
        name = path[len(base):]
        items = v.get("items")
        keys = {"pnp-tls": {"tls.crt", "tls.key", "ca.crt"}}.get(v["secretName"], {"token"})
        if (items and any(i["path"] == name for i in items)) or (not items and name in keys):
            return True
    return False


tls_servers = {}
tls_clients = []
for f, d in workloads:
    spec, tpl = d["spec"], d["spec"]["template"]
    labels = tpl["metadata"].get("labels", {})
    for k, v in spec["selector"]["matchLabels"].items():
        if labels.get(k) != v:
            err(f, d, f"selector {k}={v} does not match the pod labels")
    if d["kind"] == "StatefulSet" and spec["serviceName"] not in services:
        err(f, d, f"serviceName {spec['serviceName']} is no Service")
    pod = tpl["spec"]
    if pod.get("securityContext", {}).get("runAsUser") != 10001:
        err(f, d, "pods must run as the image's user 10001 (iceoryx2 files are owner-only)")
    vols = {v["name"]: v for v in pod.get("volumes", [])}
    claims = {c["metadata"]["name"] for c in spec.get("volumeClaimTemplates", [])}
    ann = tpl["metadata"].get("annotations", {})
    for c in pod["containers"]:
        ports = {p["name"]: p["containerPort"] for p in c.get("ports", [])}
        numbers = set(ports.values())
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            p = c.get(probe)
            if not p:
                if probe != "startupProbe":
                    err(f, d, f"container {c['name']} has no {probe}")
                continue
            port = (p.get("grpc") or p.get("httpGet") or p.get("tcpSocket") or {}).get("port")
            if "exec" in p:
                # pnp's own health check: `pnp ctl --addr=https://localhost:PORT --tls-ca=F health`.
                cmd = p["exec"]["command"]
                addr = [a.split("=", 1)[1] for a in cmd if a.startswith("--addr=")]
                port = int(addr[0].rsplit(":", 1)[1]) if addr else None
                for a in cmd:
                    if a.startswith("--tls-ca=") and not secret_file(c, vols, a.split("=", 1)[1]):
                        err(f, d, f"{probe} of {c['name']}: {a} is not where a Secret is mounted")
            if not (port in ports or port in numbers):
                err(f, d, f"{probe} of {c['name']} names port {port}, which the container does not have")
        if ann.get("prometheus.io/scrape") != "true" or int(ann.get("prometheus.io/port", 0)) not in numbers:
            err(f, d, "Prometheus annotations missing or naming a port the container does not have")
        res = c.get("resources", {})
        if not res.get("requests", {}).get("cpu") or not res.get("requests", {}).get("memory"):
            err(f, d, f"container {c['name']} has no cpu and memory requests")
        for m in c.get("volumeMounts", []):
            if m["name"] not in vols and m["name"] not in claims:
                err(f, d, f"mount {m['name']} has no volume")
        args = c.get("args", [])
        # TLS: every certificate, key and CA a process reads is in a mounted Secret.
        for a in args:
            if a.split("=", 1)[0] in ("--tls-cert", "--tls-key", "--tls-ca", "--discriminator-ca") and not secret_file(c, vols, a.split("=", 1)[1]):
                err(f, d, f"container {c['name']}: {a} is not where a Secret is mounted")
        tls_servers[c["name"]] = any(a.startswith("--tls-cert=") for a in args)
        for a in args:
            if a.startswith(("--learner=https://", "--discriminator=https://")):
                tls_clients.append((f, d, c["name"], a))
        tok = [a.split("=", 1)[1] for a in args if a.startswith("--token-file=")]
        if not tok:
            err(f, d, f"container {c['name']} gets no --token-file")
        for t in tok:
            ok = False
            for m in c.get("volumeMounts", []):
                v = vols.get(m["name"], {}).get("secret")
                if v is None:
                    continue
                items = v.get("items") or [{"path": "token"}]
                if any(f"{m['mountPath'].rstrip('/')}/{i['path']}" == t for i in items):
                    ok = True
                    if v["secretName"] not in secrets:
                        err(f, d, f"secret {v['secretName']} is not in secret.example.yaml")
            if not ok:
                err(f, d, f"--token-file={t} is not where a Secret is mounted")
    if d["kind"] == "Deployment" and "--transport=grpc" not in pod["containers"][0].get("args", []):
        err(f, d, "actors on other hosts must use --transport=grpc")

# A client that talks TLS to a Service reaches a server that serves it.
for f, d, cname, a in tls_clients:
    host = a.split("://", 1)[1].split(":", 1)[0].split(".", 1)[0]
    if host not in services:
        err(f, d, f"container {cname}: {a} names no Service")
        continue
    sel = services[host][1]["spec"].get("selector", {})
    served = [c["name"] for _, w in workloads if all(w["spec"]["template"]["metadata"]["labels"].get(k) == v for k, v in sel.items()) for c in w["spec"]["template"]["spec"]["containers"]]
    if not any(tls_servers.get(n) for n in served):
        err(f, d, f"container {cname}: {a} talks TLS to {host}, which serves no --tls-cert")

for name, (f, d) in services.items():
    sel = d["spec"].get("selector", {})
    pods = [w for _, w in workloads if all(w["spec"]["template"]["metadata"]["labels"].get(k) == v for k, v in sel.items())]
    if not pods:
        err(f, d, "selects no workload")
        continue
    names = {p["name"] for w in pods for c in w["spec"]["template"]["spec"]["containers"] for p in c.get("ports", [])}
    nums = {p["containerPort"] for w in pods for c in w["spec"]["template"]["spec"]["containers"] for p in c.get("ports", [])}
    for p in d["spec"]["ports"]:
        tp = p.get("targetPort", p["port"])
        if tp not in names and tp not in nums:
            err(f, d, f"targetPort {tp} is not a port of the selected pods")

# The endpoints the workloads are given resolve to Services with that port.
for f, d in workloads:
    for a in d["spec"]["template"]["spec"]["containers"][0].get("args", []):
        if a.startswith(("--learner=http://", "--discriminator=http://")):
            host, port = a.split("//", 1)[1].split(":")
            svc = services.get(host)
            if not svc or int(port) not in {p["port"] for p in svc[1]["spec"]["ports"]}:
                err(f, d, f"{a}: no Service {host} with port {port}")

if errors:
    print("\n".join(errors), file=sys.stderr)
    sys.exit(1)
print(f"cross-references: {len(docs)} resources, no problems")
EOF

if docker compose version >/dev/null 2>&1; then COMPOSE=(docker compose); else COMPOSE=(docker-compose); fi
log "compose: ${COMPOSE[*]} -f deploy/compose.yaml config -q"
"${COMPOSE[@]}" -f deploy/compose.yaml config -q
CONFIG3="$(PNP_ACTORS=3 "${COMPOSE[@]}" -f deploy/compose.yaml config)"
grep -q "replicas: 3" <<<"$CONFIG3" || { log "PNP_ACTORS=3 does not give the actors 3 replicas"; exit 1; }
log "all valid"
