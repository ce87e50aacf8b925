"""The checks of deploy/k8s-check.sh that read the manifests, offline (PyYAML from
deploy/requirements.txt, tomllib from Python 3.11):

  k8s-check.py DAP_SERVER

- the Deployment passes --config at the path where it mounts the ConfigMap;
- the effective configuration: `DAP_SERVER --print-config` run with the container's own args and
  DAP_* variables, every ConfigMap and Secret volume laid out under a temporary directory (the
  Secrets' keys from their templates in deploy/k8s/examples/). TLS (tls.cert, tls.key) and the
  bearer token (auth.token_file) must be on, read from Secrets mounted read-only, not readable by
  others, and the native gRPC probes (which cannot speak TLS) unused;
- the clients' Service `dap-planner` carries the gRPC port only; the metrics port is on a Service
  of its own, which is the one deploy/observability/prometheus-k8s.yml discovers;
- a NetworkPolicy selects the planner pods and admits the gRPC port only from pods labelled
  CLIENT_LABEL, the metrics port only from PROMETHEUS_LABEL pods, no address block, no rule
  without sources or ports, and no egress but DNS;
- no Secret under deploy/ holds a value and no file in the repository holds a PEM private key;
- every pod template: non-root, seccomp RuntimeDefault, no service-account token, and each
  container read-only, without privilege escalation, with every capability dropped.

Every failure is reported, then the exit status is 1.
"""
import atexit
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib

import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The labels docs/DEPLOYMENT.md and deploy/k8s/networkpolicy.yaml name.
CLIENT_LABEL = ("dap-planner/client", "true")
PROMETHEUS_LABEL = ("app.kubernetes.io/name", "prometheus")
CLIENT_SERVICE = "dap-planner"
PEM_PRIVATE_KEY = re.compile(rb"-----BEGIN [A-Z0-9 ]*PRIVATE KEY-----")

errors = []


def fail(msg):
    errors.append(msg)


def say(msg):
    print(f"k8s-check: {msg}")


def load(pattern):
    return [(f, d) for f in sorted(glob.glob(os.path.join(ROOT, pattern), recursive=True))
            for d in yaml.safe_load_all(open(f)) if d]


def rel(f):
    return os.path.relpath(f, ROOT)


def label_selects(sel, labels):
    """Whether a label selector (None or {} selects everything) selects these labels."""
    sel = sel or {}
    if any(labels.get(k) != v for k, v in (sel.get("matchLabels") or {}).items()):
        return False
    for e in sel.get("matchExpressions") or []:
        k, op, vals = e["key"], e["operator"], e.get("values") or []
        ok = {"In": k in labels and labels[k] in vals, "NotIn": labels.get(k) not in vals,
              "Exists": k in labels, "DoesNotExist": k not in labels}[op]
        if not ok:
            return False
    return True


def requires(sel, label):
    """Whether a selector admits only objects that carry `label`."""
    k, v = label
    sel = sel or {}
    return (sel.get("matchLabels") or {}).get(k) == v or any(
        e["key"] == k and e["operator"] == "In" and e.get("values") == [v]
        for e in sel.get("matchExpressions") or [])


applied = load("deploy/k8s/*.yaml")
templates = load("deploy/k8s/examples/*.yaml")
docs = [d for _, d in applied]
by_kind = lambda kind: [d for d in docs if d["kind"] == kind]
secret_templates = {d["metadata"]["name"]: d for _, d in templates if d["kind"] == "Secret"}
configmaps = {d["metadata"]["name"]: d for d in by_kind("ConfigMap")}

deps = [d for d in by_kind("Deployment") if d["metadata"]["name"] == "dap-planner"]
if len(deps) != 1:
    sys.exit("k8s-check: FAIL: expected one Deployment dap-planner in deploy/k8s/")
dep = deps[0]
pod_labels = dep["spec"]["template"]["metadata"]["labels"]
pod = dep["spec"]["template"]["spec"]
c = next(x for x in pod["containers"] if x["name"] == "dap-server")
volumes = {v["name"]: v for v in pod.get("volumes") or []}

# --- --config points at the mounted ConfigMap
cm_vol = next((v for v in volumes.values() if v.get("configMap", {}).get("name") == "dap-planner-config"), None)
args = c.get("args") or []
if cm_vol is None or "--config" not in args:
    sys.exit("k8s-check: FAIL: the Deployment neither mounts dap-planner-config nor passes --config")
mount = next(m for m in c["volumeMounts"] if m["name"] == cm_vol["name"])
want = mount["mountPath"].rstrip("/") + "/dap.toml"
if args[args.index("--config") + 1] != want:
    fail(f"the Deployment passes --config {args[args.index('--config') + 1]}, the ConfigMap is mounted as {want}")

# --- the effective configuration, with the volumes laid out under a temporary directory
tmp = tempfile.mkdtemp(prefix="dap-k8s-check.")
atexit.register(shutil.rmtree, tmp, True)
mounts = {}  # mountPath -> (kind, name, {file name: key}, readOnly, defaultMode)
for m in c.get("volumeMounts") or []:
    v, mp = volumes[m["name"]], m["mountPath"].rstrip("/")
    if "subPath" in m:
        fail(f"volume mount {mp}: subPath is not understood by this check")
        continue
    if "configMap" in v:
        kind, name = "ConfigMap", v["configMap"]["name"]
        content = (configmaps.get(name) or {}).get("data") or {}
        if name not in configmaps:
            fail(f"the Deployment mounts ConfigMap {name}, which deploy/k8s/ does not define")
    elif "secret" in v:
        kind, name = "Secret", v["secret"]["secretName"]
        t = secret_templates.get(name)
        if t is None:
            fail(f"the Deployment mounts Secret {name}, which has no template in deploy/k8s/examples/")
        content = {k: "" for k in {**((t or {}).get("data") or {}), **((t or {}).get("stringData") or {})}}
    else:
        kind, name, content = "other", m["name"], {}
    src = v.get("configMap") or v.get("secret") or {}
    files = {i["path"]: i["key"] for i in src["items"]} if src.get("items") else {k: k for k in content}
    for path, key in files.items():
        os.makedirs(os.path.dirname(tmp + mp + "/" + path), exist_ok=True)
        open(tmp + mp + "/" + path, "w").write(content.get(key, ""))
    os.makedirs(tmp + mp, exist_ok=True)
    mounts[mp] = (kind, name, files, m.get("readOnly") is True, src.get("defaultMode", 0o644))

prefixes = sorted(mounts, key=len, reverse=True)


def into_tmp(s):
    for mp in prefixes:
        if s.startswith(mp + "/"):
            return tmp + s
    return s


def origin(path):
    """(kind, name, key, readOnly, defaultMode) of the volume file a configured path names."""
    if path.startswith(tmp):
        p = path[len(tmp):]
        for mp in prefixes:
            if p.startswith(mp + "/"):
                kind, name, files, ro, mode = mounts[mp]
                return kind, name, files.get(p[len(mp) + 1:]), ro, mode
    return "image", path, None, False, None


env = {k: v for k, v in os.environ.items() if not k.startswith("DAP_")}
if c.get("envFrom"):
    fail("the container uses envFrom, whose DAP_* variables this check cannot see: set them with value")
for e in c.get("env") or []:
    if not e["name"].startswith("DAP_"):
        continue
    if "valueFrom" in e:
        if e["name"].startswith(("DAP_TLS__", "DAP_AUTH__", "DAP_CONFIG")):
            fail(f"{e['name']} comes from valueFrom, which this check cannot see: "
                 "set it with value or in the ConfigMap")
        continue
    env[e["name"]] = into_tmp(str(e.get("value", "")))
toml_text = configmaps["dap-planner-config"]["data"]["dap.toml"]
for mp in prefixes:
    for q in "\"'":
        toml_text = toml_text.replace(q + mp + "/", q + tmp + mp + "/")
open(tmp + mount["mountPath"].rstrip("/") + "/dap.toml", "w").write(toml_text)
r = subprocess.run([sys.argv[1], *[into_tmp(a) for a in args], "--print-config"],
                   env=env, capture_output=True, text=True)
if r.returncode != 0:
    sys.exit(f"k8s-check: FAIL: the Deployment's configuration is refused: {r.stderr.strip()}")
cfg = tomllib.loads(r.stdout)
say("the ConfigMap's dap.toml, with the Deployment's args and DAP_* variables, is a valid configuration")

tls, auth = cfg.get("tls", {}), cfg.get("auth", {})
if not tls.get("cert") or not tls.get("key"):
    fail("TLS is off in the shipped configuration (tls.cert and tls.key must both be set)")
if not auth.get("token_file"):
    fail("bearer-token authentication is off in the shipped configuration (auth.token_file is empty)")
tls_secrets = set()
for key, want_key in [("tls.cert", "tls.crt"), ("tls.key", "tls.key"), ("auth.token_file", None)]:
    section, field = key.split(".")
    path = cfg.get(section, {}).get(field)
    if not path:
        continue
    kind, name, got_key, ro, mode = origin(path)
    shown = path.replace(tmp, "")
    if kind != "Secret":
        fail(f"{key} = {shown} is not a file of a mounted Secret ({kind} {name})")
        continue
    if not ro:
        fail(f"{key}: Secret {name} is not mounted readOnly")
    if mode & 0o007:
        fail(f"{key}: Secret {name} is mounted with defaultMode {mode:o}, readable by others (use 0440 with fsGroup)")
    if want_key:
        t = secret_templates.get(name, {})
        if t.get("type") != "kubernetes.io/tls" or got_key != want_key:
            fail(f"{key} must be key {want_key} of a kubernetes.io/tls Secret, "
                 f"not key {got_key} of {t.get('type')} Secret {name}")
        tls_secrets.add(name)
if len(tls_secrets) > 1:
    fail(f"tls.cert and tls.key come from different Secrets: {sorted(tls_secrets)}")
if tls.get("cert"):
    for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
        if "grpc" in (c.get(kind) or {}):
            fail(f"{kind} is a native gRPC probe, which cannot speak TLS")

port_of = lambda addr: int(addr.rsplit(":", 1)[1])
grpc_port, metrics_port = port_of(cfg["addr"]), port_of(cfg["metrics_addr"])
cports = {p["name"]: p["containerPort"] for p in c.get("ports") or [] if "name" in p}
for name, port in [("grpc", grpc_port), ("metrics", metrics_port)]:
    if cports.get(name) != port:
        fail(f"container port {name} is {cports.get(name)}, the configuration listens on {port}")
if tls.get("cert") and auth.get("token_file"):
    say(f"TLS from Secret {', '.join(sorted(tls_secrets))}, bearer token from Secret "
        f"{origin(auth['token_file'])[1]} (read-only); gRPC :{grpc_port}, metrics :{metrics_port}")


def resolve(port):
    return cports.get(port) if isinstance(port, str) else port


# --- Services: the clients' one carries gRPC only, metrics have their own
services = {d["metadata"]["name"]: d for d in by_kind("Service")
            if d["spec"].get("selector") and label_selects({"matchLabels": d["spec"]["selector"]}, pod_labels)}
targets = {n: {resolve(p.get("targetPort", p["port"])) for p in s["spec"].get("ports") or []}
           for n, s in services.items()}
if CLIENT_SERVICE not in services:
    fail(f"no Service {CLIENT_SERVICE} selects the planner pods")
elif targets[CLIENT_SERVICE] != {grpc_port}:
    what = "the metrics port" if metrics_port in targets[CLIENT_SERVICE] else f"ports {sorted(targets[CLIENT_SERVICE])}"
    fail(f"the clients' Service {CLIENT_SERVICE} exposes {what}; it must carry the gRPC port {grpc_port} only")
metrics_services = set()
for n, t in targets.items():
    if metrics_port in t:
        if t != {metrics_port}:
            fail(f"Service {n} exposes the metrics port together with ports {sorted(t - {metrics_port})}")
        elif services[n]["spec"].get("type", "ClusterIP") != "ClusterIP":
            fail(f"Service {n} exposes the metrics port outside the cluster (type {services[n]['spec']['type']})")
        else:
            metrics_services.add(n)
prom = yaml.safe_load(open(os.path.join(ROOT, "deploy/observability/prometheus-k8s.yml")))
for job in prom.get("scrape_configs") or []:
    for sd in job.get("dns_sd_configs") or []:
        for name in sd.get("names") or []:
            if name.split(".")[0] not in metrics_services or sd.get("port") != metrics_port:
                fail(f"prometheus-k8s.yml job {job['job_name']} scrapes {name}:{sd.get('port')}, not a metrics-only "
                     f"Service of the planner ({', '.join(sorted(metrics_services)) or 'none'}) on port {metrics_port}")
if CLIENT_SERVICE in services and targets[CLIENT_SERVICE] == {grpc_port}:
    say(f"Service {CLIENT_SERVICE}: gRPC :{grpc_port} only; "
        f"metrics: {', '.join(sorted(metrics_services)) or 'no Service'}")

# --- NetworkPolicy
policies = [d for d in by_kind("NetworkPolicy") if label_selects(d["spec"].get("podSelector"), pod_labels)]


def types(p):
    s = p["spec"]
    return s.get("policyTypes") or ["Ingress"] + (["Egress"] if "egress" in s else [])


def covered(port):
    """The planner ports a NetworkPolicy port entry admits."""
    if port.get("port") is None:
        return {grpc_port, metrics_port}
    lo = resolve(port["port"])
    hi = port.get("endPort", lo)
    return {p for p in (grpc_port, metrics_port) if lo is not None and lo <= p <= hi}


if not policies:
    fail("no NetworkPolicy selects the planner pods: every pod may connect to every port")
else:
    ingress = [r for p in policies if "Ingress" in types(p) for r in p["spec"].get("ingress") or []]
    if not any("Ingress" in types(p) for p in policies):
        fail("no NetworkPolicy restricts ingress to the planner pods (policyTypes lacks Ingress)")
    admitted = set()
    for r in ingress:
        peers, ports = r.get("from") or [], r.get("ports") or []
        if not peers:
            fail("an ingress rule has no `from`: it admits every source")
        if not ports:
            fail("an ingress rule has no `ports`: it admits every port")
        for port in ports:
            for p in covered(port):
                need = CLIENT_LABEL if p == grpc_port else PROMETHEUS_LABEL
                for peer in peers:
                    if "ipBlock" in peer:
                        fail(f"port {p} admits the address block {peer['ipBlock'].get('cidr')}")
                    elif not requires(peer.get("podSelector"), need):
                        fail(f"port {p} admits pods without the label {need[0]}: {need[1]} ({peer})")
                    elif "namespaceSelector" in peer and not (peer["namespaceSelector"] or {}):
                        fail(f"port {p} admits {need[0]}: {need[1]} pods of every namespace (namespaceSelector: {{}})")
                    elif (p == grpc_port and "namespaceSelector" in peer
                          and not requires(peer["namespaceSelector"], CLIENT_LABEL)):
                        fail(f"port {p} admits namespaces without the label {CLIENT_LABEL[0]}: {CLIENT_LABEL[1]}")
                    else:
                        admitted.add(p)
    for p, who in [(grpc_port, "clients"), (metrics_port, "Prometheus")]:
        if p not in admitted:
            fail(f"no NetworkPolicy rule admits {who} to port {p}")
    if not any("Egress" in types(p) for p in policies):
        fail("no NetworkPolicy restricts egress from the planner pods (policyTypes lacks Egress)")
    egress = [r for p in policies if "Egress" in types(p) for r in p["spec"].get("egress") or []]
    for r in egress:
        if not r.get("ports") or any(x.get("port") != 53 or "endPort" in x for x in r["ports"]):
            fail(f"an egress rule allows more than DNS (port 53): {r}")
    say(f"NetworkPolicy {', '.join(p['metadata']['name'] for p in policies)}: gRPC from "
        f"{CLIENT_LABEL[0]}={CLIENT_LABEL[1]} pods, metrics from {PROMETHEUS_LABEL[0]}={PROMETHEUS_LABEL[1]} pods, "
        f"{'egress to DNS only' if egress else 'no egress'}")

# --- no committed key material
secrets = 0
for f in sorted(glob.glob(os.path.join(ROOT, "deploy/**/*.y*ml"), recursive=True)):
    for d in yaml.safe_load_all(open(f)):
        if isinstance(d, dict) and d.get("kind") == "Secret":
            secrets += 1
            for field in ("data", "stringData"):
                for k, v in (d.get(field) or {}).items():
                    if v not in (None, ""):
                        fail(f"{rel(f)}: Secret {d['metadata']['name']} commits a value for {k}: keep templates empty, "
                             "create the Secret with kubectl")
ls = subprocess.run(["git", "-C", ROOT, "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                    capture_output=True)
files = ([os.path.join(ROOT, p.decode()) for p in ls.stdout.split(b"\0") if p] if ls.returncode == 0
         else [os.path.join(d, n) for d, _, ns in os.walk(ROOT) for n in ns])
scanned = 0
for f in files:
    if os.path.isfile(f) and not os.path.islink(f) and os.path.getsize(f) <= 1 << 20:
        scanned += 1
        if PEM_PRIVATE_KEY.search(open(f, "rb").read()):
            fail(f"{rel(f)} holds a PEM private key")
say(f"{secrets} Secret templates under deploy/ hold no values; no PEM private key in {scanned} files")

# --- pod hardening
workloads = 0
for d in docs:
    t = d.get("spec", {}).get("template") or d.get("spec", {}).get("jobTemplate", {}).get("spec", {}).get("template")
    if not t:
        continue
    workloads += 1
    what, ps = f"{d['kind']} {d['metadata']['name']}", t["spec"]
    psc = ps.get("securityContext") or {}
    if ps.get("automountServiceAccountToken") is not False:
        fail(f"{what}: automountServiceAccountToken is not false")
    for k in ("hostNetwork", "hostPID", "hostIPC"):
        if ps.get(k):
            fail(f"{what}: {k}")
    for ct in ps.get("initContainers", []) + ps["containers"]:
        sc = ct.get("securityContext") or {}
        if not sc.get("runAsNonRoot", psc.get("runAsNonRoot")):
            fail(f"{what}/{ct['name']}: runAsNonRoot is not true")
        if (sc.get("seccompProfile") or psc.get("seccompProfile") or {}).get("type") != "RuntimeDefault":
            fail(f"{what}/{ct['name']}: seccompProfile is not RuntimeDefault")
        if sc.get("allowPrivilegeEscalation") is not False or sc.get("privileged"):
            fail(f"{what}/{ct['name']}: allowPrivilegeEscalation is not false")
        if sc.get("readOnlyRootFilesystem") is not True:
            fail(f"{what}/{ct['name']}: readOnlyRootFilesystem is not true")
        caps = sc.get("capabilities") or {}
        if "ALL" not in (caps.get("drop") or []) or caps.get("add"):
            fail(f"{what}/{ct['name']}: capabilities do not drop ALL (or add some)")
say(f"{workloads} pod templates: non-root, seccomp RuntimeDefault, read-only root, "
    "no privilege escalation, no capabilities")

for e in errors:
    print(f"k8s-check: FAIL: {e}", file=sys.stderr)
sys.exit(1 if errors else 0)
