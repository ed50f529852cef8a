#!/usr/bin/env python3
"""Validates the Kubernetes manifests of deploy/k8s.

For the base and each overlay it renders the kustomization (`kubectl kustomize DIR`), validates
every object against the Kubernetes 1.32 JSON schemas (kubernetes-validate, strict: an unknown
field is an error) and lints what the schemas cannot see: the security context of every pod and
container, resources, the /tmp emptyDir, the API's probes, ports and grace period, that every
ConfigMap or Secret reference resolves, that the Service, HPA and PDB select the API pods, that no
replica migrates the database, that the sandbox memory limits fit the containers, the GPU trainer
of production, the Prometheus snippet, and that the Grafana dashboard only queries metrics and
labels that services/infer-api/src/metrics.rs exports.

    "$(bash deploy/k8s/setup.sh)" deploy/k8s/check.py [REPO_ROOT]

REPO_ROOT defaults to the repository this file is in. Prints one line per failed check and a
summary line (`k8s: N passed, M failed`); exits 1 when a check failed, 2 when it could not run
(kubectl or kustomize missing or failing counts as a failure of that target). $KUBECTL names the
kubectl to use.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import kubernetes_validate
import yaml

K8S_VERSION = "1.32.0"
TARGETS = ["base", "overlays/dev", "overlays/production"]
# The Secret the manifests read but do not define (created by hand, see base/secret.example.yaml).
EXTERNAL_SECRET = "squeezepose"
UID = 65532
API = "squeezepose-infer-api"
GPU = "squeezepose-trainer-worker-gpu"
# Request deadline (30 s) + shutdown delay (5 s): the API's grace period must exceed it.
MIN_API_GRACE = 35
# Sandboxed child processes: (binary, memory variable, its default in MiB) (README, Isolation).
SANDBOX_MEMORY = {
    "squeezepose-infer-api": ("SQUEEZEPOSE_SCENE_CHECK_MEMORY_MB", 4096),
    "squeezepose-render-worker": ("SQUEEZEPOSE_RENDER_JOB_MEMORY_MB", 8192),
    "squeezepose-trainer-worker": ("SQUEEZEPOSE_TRAIN_JOB_MEMORY_MB", 16384),
}
POD_KINDS = {"Deployment", "Job", "StatefulSet", "DaemonSet", "ReplicaSet"}


class Checker:
    def __init__(self) -> None:
        self.passed = 0
        self.failures: list[str] = []

    def check(self, ok: bool, where: str, message: str) -> bool:
        if ok:
            self.passed += 1
        else:
            line = f"FAIL {where}: {message}"
            self.failures.append(line)
            print(line, flush=True)
        return ok


# ---------------------------------------------------------------------------------------------
# Quantities

_BIN = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "Pi": 2**50, "Ei": 2**60}
_DEC = {"n": 1e-9, "u": 1e-6, "m": 1e-3, "": 1, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12,
        "P": 1e15, "E": 1e18}


def quantity(q) -> float | None:
    """A Kubernetes quantity as a number (bytes, cores), None when it does not parse."""
    if isinstance(q, (int, float)):
        return float(q)
    m = re.fullmatch(r"([0-9.]+(?:[eE][-+]?[0-9]+)?)([A-Za-z]*)", str(q))
    if not m:
        return None
    num, suffix = float(m.group(1)), m.group(2)
    if suffix in _BIN:
        return num * _BIN[suffix]
    if suffix in _DEC:
        return num * _DEC[suffix]
    return None


# ---------------------------------------------------------------------------------------------
# What /metrics exports, read from the source

def exported_metrics(metrics_rs: Path) -> dict[str, set[str]]:
    """Series name -> label names, as prometheus-client encodes the registry of metrics.rs:
    the registry's prefix, `_total` on counters, `_bucket` (with `le`), `_sum`, `_count` on
    histograms."""
    src = metrics_rs.read_text()
    prefix_m = re.search(r'Registry::with_prefix\("([A-Za-z0-9_]+)"\)', src)
    prefix = prefix_m.group(1) + "_" if prefix_m else ""
    label_structs = {
        name: set(re.findall(r"^\s*(?:pub\s+)?([a-z_][a-z0-9_]*)\s*:", body, re.M))
        for name, body in re.findall(r"struct\s+(\w+Labels)\s*\{([^}]*)\}", src)
    }
    struct_m = re.search(r"pub struct Metrics\s*\{(.*?)\n\}", src, re.S)
    fields: dict[str, str] = {}
    if struct_m:
        for name, ty in re.findall(r"^\s*([a-z_][a-z0-9_]*)\s*:\s*([^\n]+?),\s*$",
                                   struct_m.group(1), re.M):
            fields[name] = ty
    out: dict[str, set[str]] = {}
    for name, var in re.findall(
        r'registry\.register\(\s*"([A-Za-z0-9_]+)"\s*,\s*"(?:[^"\\]|\\.)*"\s*,\s*(\w+)\.clone\(\)',
        src, re.S,
    ):
        ty = fields.get(var, "")
        labels: set[str] = set()
        fam = re.match(r"Family<\s*(\w+)\s*,\s*(\w+)", ty)
        if fam:
            labels = label_structs.get(fam.group(1), set())
            kind = fam.group(2)
        else:
            kind = ty.split("<")[0].strip()
        full = prefix + name
        if kind == "Counter":
            out[full + "_total"] = labels
        elif kind == "Histogram":
            out[full + "_bucket"] = labels | {"le"}
            out[full + "_sum"] = labels
            out[full + "_count"] = labels
        elif kind == "Gauge":
            out[full] = labels
        else:
            out[full] = labels  # unknown kind: accept the bare name
    return out


PROMQL_WORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "and",
                "or", "unless", "offset"}


def check_promql(c: Checker, where: str, expr: str, metrics: dict[str, set[str]],
                 target_labels: set[str]) -> None:
    used = set(re.findall(r"\b(squeezepose_[A-Za-z0-9_]+)\b", expr))
    for name in sorted(used):
        c.check(name in metrics, where, f"queries {name}, which /metrics does not export "
                f"(exported: {', '.join(sorted(metrics))})")
    allowed = set(target_labels)
    for name in used:
        allowed |= metrics.get(name, set())
    labels: set[str] = set()
    for group in re.findall(r"\b(?:by|without|on|ignoring)\s*\(([^)]*)\)", expr):
        labels |= {x.strip() for x in group.split(",") if x.strip()}
    for body in re.findall(r"\{([^}]*)\}", expr):
        if body.startswith("{"):  # a legend template, not a matcher
            continue
        labels |= set(re.findall(r"([A-Za-z_][A-Za-z0-9_]*)\s*(?:=~|!~|!=|=)", body))
    for label in sorted(labels - PROMQL_WORDS):
        c.check(label in allowed, where, f"uses label {label!r}, not one of "
                f"{', '.join(sorted(allowed))}")


# ---------------------------------------------------------------------------------------------
# Helpers over the rendered objects

def ref(obj: dict) -> str:
    return f"{obj.get('kind')}/{obj.get('metadata', {}).get('name')}"


def pod_spec(obj: dict) -> dict | None:
    if obj.get("kind") in POD_KINDS:
        return obj.get("spec", {}).get("template", {}).get("spec")
    return None


def pod_labels(obj: dict) -> dict:
    return obj.get("spec", {}).get("template", {}).get("metadata", {}).get("labels") or {}


def selects(selector: dict | None, labels: dict) -> bool:
    """Whether a label selector (matchLabels / matchExpressions, or a Service's plain map)
    selects `labels`. An empty selector selects nothing here (never what we want)."""
    if not selector:
        return False
    if "matchLabels" in selector or "matchExpressions" in selector:
        ml = selector.get("matchLabels") or {}
        exprs = selector.get("matchExpressions") or []
        if not ml and not exprs:
            return False
        if any(labels.get(k) != v for k, v in ml.items()):
            return False
        for e in exprs:
            key, op, values = e.get("key"), e.get("operator"), e.get("values") or []
            if op == "In" and labels.get(key) not in values:
                return False
            if op == "NotIn" and labels.get(key) in values:
                return False
            if op == "Exists" and key not in labels:
                return False
            if op == "DoesNotExist" and key in labels:
                return False
        return True
    return all(labels.get(k) == v for k, v in selector.items())


def containers(spec: dict) -> list[dict]:
    return list(spec.get("initContainers") or []) + list(spec.get("containers") or [])


def env_value(container: dict, name: str) -> str | None:
    for e in container.get("env") or []:
        if e.get("name") == name and "value" in e:
            return e["value"]
    return None


# ---------------------------------------------------------------------------------------------
# The checks of one rendered target

def lint(c: Checker, target: str, docs: list[dict], external_keys: set[str],
         metrics: dict[str, set[str]]) -> None:
    t = f"[{target}]"
    by_kind: dict[str, dict[str, dict]] = {}
    for d in docs:
        by_kind.setdefault(d["kind"], {})[d["metadata"]["name"]] = d
    configmaps = {n: set((d.get("data") or {}) | (d.get("binaryData") or {}))
                  for n, d in by_kind.get("ConfigMap", {}).items()}
    secrets = {n: set((d.get("data") or {}) | (d.get("stringData") or {}))
               for n, d in by_kind.get("Secret", {}).items()}

    c.check(not secrets, t, f"the output defines Secret(s) {sorted(secrets)}: no secret belongs "
            "in the kustomization (base/secret.example.yaml is an example, not listed)")

    def configmap_ok(where: str, name: str, key: str | None, optional: bool) -> None:
        if optional and name not in configmaps:
            c.passed += 1
            return
        if c.check(name in configmaps, where, f"refers to ConfigMap {name!r}, which the output "
                   f"does not define (defined: {sorted(configmaps)})") and key is not None:
            c.check(optional or key in configmaps[name], where,
                    f"refers to key {key!r} of ConfigMap {name!r}, which has {sorted(configmaps[name])}")

    def secret_ok(where: str, name: str, key: str | None, optional: bool) -> None:
        if name in secrets:
            keys = secrets[name]
        elif name == EXTERNAL_SECRET:
            keys = external_keys
        else:
            c.check(optional, where, f"refers to Secret {name!r}: neither defined by the output "
                    f"nor the documented external Secret {EXTERNAL_SECRET!r}")
            return
        if key is not None:
            c.check(optional or key in keys, where, f"refers to key {key!r} of Secret {name!r}, "
                    f"not among its documented keys {sorted(keys)}")
        else:
            c.passed += 1

    # Every object (and pod template) is labelled as part of squeezepose.
    for d in docs:
        labels = d["metadata"].get("labels") or {}
        c.check(labels.get("app.kubernetes.io/part-of") == "squeezepose", f"{t} {ref(d)}",
                "lacks the label app.kubernetes.io/part-of: squeezepose")

    workloads = [d for d in docs if pod_spec(d) is not None]
    for w in workloads:
        where = f"{t} {ref(w)}"
        spec = pod_spec(w)
        labels = pod_labels(w)
        c.check(labels.get("app.kubernetes.io/part-of") == "squeezepose"
                and bool(labels.get("app.kubernetes.io/name")), where,
                "pod template lacks app.kubernetes.io/part-of: squeezepose or app.kubernetes.io/name")
        if w["kind"] != "Job":
            c.check(selects(w["spec"].get("selector"), labels), where,
                    "selector does not select its own pod template")
        psc = spec.get("securityContext") or {}
        for key, want in (("runAsNonRoot", True), ("runAsUser", UID), ("runAsGroup", UID),
                          ("fsGroup", UID)):
            c.check(psc.get(key) == want, where,
                    f"pod securityContext.{key} is {psc.get(key)!r}, want {want!r}")
        c.check((psc.get("seccompProfile") or {}).get("type") == "RuntimeDefault", where,
                "pod securityContext.seccompProfile.type is not RuntimeDefault")
        volumes = {v["name"]: v for v in spec.get("volumes") or []}
        for v in volumes.values():
            if "configMap" in v:
                cm = v["configMap"]
                for item in cm.get("items") or [None]:
                    configmap_ok(f"{where} volume {v['name']}", cm.get("name"),
                                 item["key"] if item else None, bool(cm.get("optional")))
            if "secret" in v:
                s = v["secret"]
                for item in s.get("items") or [None]:
                    secret_ok(f"{where} volume {v['name']}", s.get("secretName"),
                              item["key"] if item else None, bool(s.get("optional")))
        for ctr in containers(spec):
            cw = f"{where} container {ctr['name']}"
            image = ctr.get("image", "")
            c.check(bool(re.search(r":[^/:]+$", image)) and not image.endswith(":latest"), cw,
                    f"image {image!r} has no explicit tag (or is :latest)")
            res = ctr.get("resources") or {}
            req, lim = res.get("requests") or {}, res.get("limits") or {}
            c.check("cpu" in req and "memory" in req, cw,
                    "resources.requests lacks cpu or memory")
            c.check("memory" in lim, cw, "resources.limits.memory is not set")
            if "memory" in req and "memory" in lim:
                rq, lm = quantity(req["memory"]), quantity(lim["memory"])
                c.check(rq is not None and lm is not None and rq <= lm, cw,
                        f"memory request {req['memory']} exceeds the limit {lim['memory']}")
            sc = ctr.get("securityContext") or {}
            c.check(sc.get("readOnlyRootFilesystem") is True, cw,
                    "securityContext.readOnlyRootFilesystem is not true")
            c.check(sc.get("allowPrivilegeEscalation") is False, cw,
                    "securityContext.allowPrivilegeEscalation is not false")
            c.check("ALL" in ((sc.get("capabilities") or {}).get("drop") or []), cw,
                    "securityContext.capabilities.drop does not hold ALL")
            c.check(not sc.get("privileged"), cw, "runs privileged")
            mounts = {m["mountPath"]: m for m in ctr.get("volumeMounts") or []}
            for m in mounts.values():
                c.check(m["name"] in volumes, cw,
                        f"mounts volume {m['name']!r}, which the pod does not define")
            tmp = mounts.get("/tmp")
            tmp_vol = volumes.get(tmp["name"]) if tmp else None
            c.check(tmp_vol is not None and "emptyDir" in tmp_vol
                    and bool((tmp_vol["emptyDir"] or {}).get("sizeLimit")), cw,
                    "has no emptyDir volume with a sizeLimit mounted at /tmp")
            for e in ctr.get("env") or []:
                vf = e.get("valueFrom") or {}
                ew = f"{cw} env {e['name']}"
                if "configMapKeyRef" in vf:
                    r = vf["configMapKeyRef"]
                    configmap_ok(ew, r.get("name"), r.get("key"), bool(r.get("optional")))
                if "secretKeyRef" in vf:
                    r = vf["secretKeyRef"]
                    secret_ok(ew, r.get("name"), r.get("key"), bool(r.get("optional")))
            for ef in ctr.get("envFrom") or []:
                if "configMapRef" in ef:
                    configmap_ok(f"{cw} envFrom", ef["configMapRef"].get("name"), None,
                                 bool(ef["configMapRef"].get("optional")))
                if "secretRef" in ef:
                    secret_ok(f"{cw} envFrom", ef["secretRef"].get("name"), None,
                              bool(ef["secretRef"].get("optional")))
            argv = list(ctr.get("command") or []) + list(ctr.get("args") or [])
            # Replicas never migrate; only the migrate Job does.
            if w["kind"] != "Job":
                migrate_env = str(env_value(ctr, "SQUEEZEPOSE_MIGRATE") or "").lower()
                c.check("--migrate" not in argv and "migrate" not in argv
                        and migrate_env not in ("true", "1", "yes"), cw,
                        "migrates the database itself (only the Job squeezepose-migrate may)")
            # The sandboxed child's memory limit fits the container's.
            binary = os.path.basename(argv[0]) if argv else ""
            if binary in SANDBOX_MEMORY and "migrate" not in argv[1:] and "memory" in lim:
                var, default = SANDBOX_MEMORY[binary]
                raw = env_value(ctr, var)
                mib = default if raw is None else (0 if raw in ("0", "none") else int(raw))
                limit_mib = (quantity(lim["memory"]) or 0) / 2**20
                c.check(0 < mib < limit_mib, cw, f"{var} is {mib} MiB ({'default' if raw is None else 'set'}),"
                        f" not below the container's memory limit of {limit_mib:.0f} MiB")

    # The API: probes, ports, grace period, annotations, Service, HPA, PDB.
    api = by_kind.get("Deployment", {}).get(API)
    if not c.check(api is not None, t, f"no Deployment {API}"):
        return
    aw = f"{t} {ref(api)}"
    spec = pod_spec(api)
    labels = pod_labels(api)
    ctrs = {x["name"]: x for x in spec.get("containers") or []}
    ctr = ctrs.get("infer-api")
    if c.check(ctr is not None, aw, "has no container named infer-api"):
        ports = {p.get("name"): p.get("containerPort") for p in ctr.get("ports") or []}
        c.check(ports.get("http") == 8080 and ports.get("grpc") == 50051, aw,
                f"containerPorts are {ports}, want http 8080 and grpc 50051")
        for env, pname in (("SQUEEZEPOSE_LISTEN", "http"), ("SQUEEZEPOSE_GRPC_LISTEN", "grpc")):
            val = env_value(ctr, env) or ""
            c.check(val.startswith("0.0.0.0:") and val.rsplit(":", 1)[-1] == str(ports.get(pname)),
                    aw, f"{env} is {val!r}: not 0.0.0.0 on the {pname} containerPort {ports.get(pname)}")
        for probe, path in (("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")):
            get = (ctr.get(probe) or {}).get("httpGet") or {}
            c.check(get.get("path") == path, aw,
                    f"{probe}.httpGet.path is {get.get('path')!r}, want {path}")
            c.check(get.get("port") in ("http", 8080), aw,
                    f"{probe}.httpGet.port is {get.get('port')!r}, want the http port")
        if "startupProbe" in ctr:
            get = ctr["startupProbe"].get("httpGet") or {}
            c.check(get.get("path") == "/healthz" and get.get("port") in ("http", 8080), aw,
                    "startupProbe is not an httpGet of /healthz on the http port")
        ann = api["spec"]["template"].get("metadata", {}).get("annotations") or {}
        c.check(ann.get("prometheus.io/scrape") == "true"
                and ann.get("prometheus.io/port") == str(ports.get("http"))
                and ann.get("prometheus.io/path") == "/metrics", aw,
                f"pod annotations {ann} do not point Prometheus at /metrics on the http port")
        mounts = {m["mountPath"]: m for m in ctr.get("volumeMounts") or []}
        cfg_path = env_value(ctr, "SQUEEZEPOSE_CONFIG")
        if cfg_path:
            vols = {v["name"]: v for v in spec.get("volumes") or []}
            found = False
            for mp, m in mounts.items():
                if cfg_path == mp and m.get("subPath"):
                    found = True
                elif cfg_path.startswith(mp.rstrip("/") + "/") and "configMap" in vols.get(m["name"], {}):
                    rel = cfg_path[len(mp.rstrip("/")) + 1:]
                    items = vols[m["name"]]["configMap"].get("items") or []
                    found = found or any(i.get("path") == rel for i in items)
            c.check(found, aw, f"SQUEEZEPOSE_CONFIG={cfg_path} is not a file mounted from a ConfigMap")
    grace = spec.get("terminationGracePeriodSeconds", 30)
    c.check(grace > MIN_API_GRACE, aw, f"terminationGracePeriodSeconds is {grace}, must exceed "
            f"{MIN_API_GRACE} (30 s request deadline + 5 s shutdown delay)")

    # No other workload's pods are taken by the API's (or any Deployment's) selector.
    deployments = by_kind.get("Deployment", {})
    for name, d in deployments.items():
        for other, o in deployments.items():
            if other != name:
                c.check(not selects(d["spec"].get("selector"), pod_labels(o)), f"{t} {ref(d)}",
                        f"selector also selects the pods of Deployment {other}")

    svc = by_kind.get("Service", {}).get(API)
    if c.check(svc is not None, t, f"no Service {API}"):
        sw = f"{t} {ref(svc)}"
        sel = svc["spec"].get("selector")
        c.check(selects(sel, labels), sw, f"selector {sel} does not match the API pod labels {labels}")
        for w in workloads:
            if w is not api:
                c.check(not selects(sel, pod_labels(w)), sw, f"selector also matches {ref(w)}")
        ports = {p.get("name"): p for p in svc["spec"].get("ports") or []}
        cports = {p.get("name"): p.get("containerPort") for p in (ctr or {}).get("ports") or []}
        for pname, num in (("http", 8080), ("grpc", 50051)):
            p = ports.get(pname) or {}
            tp = p.get("targetPort")
            c.check(p.get("port") == num and (tp in cports or tp == cports.get(pname)), sw,
                    f"port {pname} is {p or 'missing'}, want {num} to the container's {pname} port")

    replicas = api["spec"].get("replicas", 1)
    hpa = by_kind.get("HorizontalPodAutoscaler", {}).get(API)
    if c.check(hpa is not None, t, f"no HorizontalPodAutoscaler {API}"):
        hw = f"{t} {ref(hpa)}"
        tr = hpa["spec"].get("scaleTargetRef") or {}
        c.check(tr.get("kind") == "Deployment" and tr.get("name") == API
                and tr.get("apiVersion") == "apps/v1", hw,
                f"scaleTargetRef {tr} is not the Deployment {API}")
        lo, hi = hpa["spec"].get("minReplicas", 1), hpa["spec"].get("maxReplicas")
        c.check(hi is not None and lo <= hi, hw, f"minReplicas {lo} > maxReplicas {hi}")
        c.check(lo <= replicas <= (hi or replicas), hw,
                f"the Deployment's replicas ({replicas}) are outside {lo}..{hi}")
        cpu = [m for m in hpa["spec"].get("metrics") or []
               if m.get("type") == "Resource" and m["resource"].get("name") == "cpu"]
        c.check(bool(cpu) and cpu[0]["resource"]["target"].get("type") == "Utilization", hw,
                "does not scale on CPU utilization")
    pdbs = by_kind.get("PodDisruptionBudget", {})
    pdb = pdbs.get(API)
    if target != "overlays/dev":
        c.check(pdb is not None, t, f"no PodDisruptionBudget {API}")
    if pdb is not None:
        pw = f"{t} {ref(pdb)}"
        c.check(selects(pdb["spec"].get("selector"), labels), pw,
                "selector does not match the API pod labels")
        for w in workloads:
            if w is not api:
                c.check(not selects(pdb["spec"].get("selector"), pod_labels(w)), pw,
                        f"selector also matches {ref(w)}")
        floor = hpa["spec"].get("minReplicas", 1) if hpa else replicas
        ma = pdb["spec"].get("minAvailable")
        if isinstance(ma, int):
            c.check(ma < min(floor, replicas) or ma == 0, pw,
                    f"minAvailable {ma} leaves no pod evictable at {min(floor, replicas)} replicas")

    # The migrate Job.
    job = by_kind.get("Job", {}).get("squeezepose-migrate")
    if c.check(job is not None, t, "no Job squeezepose-migrate"):
        jw = f"{t} {ref(job)}"
        js = pod_spec(job)
        argv = [a for x in js.get("containers") or [] for a in (x.get("command") or []) + (x.get("args") or [])]
        c.check("migrate" in argv, jw, f"command {argv} does not run migrate")
        c.check(js.get("restartPolicy") in ("OnFailure", "Never"), jw,
                f"restartPolicy is {js.get('restartPolicy')!r}")
        c.check(job["spec"].get("backoffLimit") is not None
                and job["spec"].get("ttlSecondsAfterFinished") is not None, jw,
                "backoffLimit or ttlSecondsAfterFinished is not set")

    # The GPU trainer (production only).
    gpu = deployments.get(GPU)
    if target == "overlays/production":
        if c.check(gpu is not None, t, f"no Deployment {GPU}"):
            gw = f"{t} {ref(gpu)}"
            gs = pod_spec(gpu)
            gpus = [quantity(((x.get("resources") or {}).get("limits") or {}).get("nvidia.com/gpu", 0)) or 0
                    for x in gs.get("containers") or []]
            c.check(any(g >= 1 for g in gpus), gw, "no container has limits nvidia.com/gpu >= 1")
            c.check(bool(gs.get("nodeSelector") or gs.get("affinity")), gw,
                    "has no nodeSelector or affinity for GPU nodes")
            c.check(any("gpu" in (tol.get("key") or "") for tol in gs.get("tolerations") or []), gw,
                    "has no toleration for the GPU nodes' taint")
            c.check(all("cuda" in (x.get("image") or "") for x in gs.get("containers") or []), gw,
                    "image is not the CUDA build")
            c.check(bool(spec.get("topologySpreadConstraints")), aw,
                    "the API has no topologySpreadConstraints in production")
            for tsc in spec.get("topologySpreadConstraints") or []:
                c.check(selects(tsc.get("labelSelector"), labels), aw,
                        f"topologySpreadConstraint on {tsc.get('topologyKey')} does not select the API pods")
    else:
        c.check(gpu is None, t, f"Deployment {GPU} belongs to production only")

    # Monitoring: the Prometheus snippet and the Grafana dashboard.
    scrape = by_kind.get("ConfigMap", {}).get("squeezepose-prometheus-scrape")
    target_labels = {"job", "instance"}
    if c.check(scrape is not None, t, "no ConfigMap squeezepose-prometheus-scrape"):
        sw = f"{t} {ref(scrape)}"
        for key, text in (scrape.get("data") or {}).items():
            try:
                conf = yaml.safe_load(text) or {}
            except yaml.YAMLError as e:
                c.check(False, sw, f"{key} is not YAML: {e}")
                continue
            jobs = conf.get("scrape_configs") or []
            c.check(bool(jobs), sw, f"{key} has no scrape_configs")
            for j in jobs:
                roles = [s.get("role") for s in j.get("kubernetes_sd_configs") or []]
                c.check("pod" in roles, sw, f"job {j.get('job_name')}: no kubernetes_sd_configs role pod")
                rules = j.get("relabel_configs") or []
                keep = {tuple(r.get("source_labels") or []): str(r.get("regex", "(.*)"))
                        for r in rules if r.get("action") == "keep"}
                c.check(keep.get(("__meta_kubernetes_pod_annotation_prometheus_io_scrape",)) == "true",
                        sw, f"job {j.get('job_name')}: does not keep the pods annotated prometheus.io/scrape")
                c.check(keep.get(("__meta_kubernetes_pod_label_app_kubernetes_io_part_of",)) == "squeezepose",
                        sw, f"job {j.get('job_name')}: does not keep the pods labelled part-of squeezepose")
                target_labels |= {r["target_label"] for r in rules
                                  if r.get("target_label") and not r["target_label"].startswith("__")}
    dash_cm = by_kind.get("ConfigMap", {}).get("squeezepose-grafana-dashboard")
    if c.check(dash_cm is not None, t, "no ConfigMap squeezepose-grafana-dashboard"):
        dw = f"{t} {ref(dash_cm)}"
        c.check((dash_cm["metadata"].get("labels") or {}).get("grafana_dashboard") == "1", dw,
                "lacks the label grafana_dashboard: \"1\"")
        for key, text in (dash_cm.get("data") or {}).items():
            try:
                dash = json.loads(text)
            except json.JSONDecodeError as e:
                c.check(False, dw, f"{key} is not JSON: {e}")
                continue
            exprs = []
            for p in dash.get("panels") or []:
                for sub in [p] + list(p.get("panels") or []):
                    for tg in sub.get("targets") or []:
                        exprs.append((f"panel {sub.get('title')!r}", tg.get("expr", "")))
            for v in (dash.get("templating") or {}).get("list") or []:
                q = v.get("query")
                if isinstance(q, dict):
                    q = q.get("query")
                if v.get("type") == "query" and isinstance(q, str):
                    exprs.append((f"variable {v.get('name')!r}", q))
            c.check(len(exprs) > 0, dw, f"{key} has no queries")
            for what, expr in exprs:
                check_promql(c, f"{dw} {what}", expr, metrics, target_labels)


# ---------------------------------------------------------------------------------------------

def validate_schema(c: Checker, where: str, doc: dict) -> None:
    try:
        version = kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
        c.check(version == "1.32", where, f"validated against schema version {version}, not 1.32")
    except kubernetes_validate.ValidationError as e:
        path = ".".join(str(p) for p in e.path)
        c.check(False, where, f"schema {K8S_VERSION} (strict): {path}: {e.message}")
    except kubernetes_validate.SchemaNotFoundError as e:
        c.check(False, where, f"no schema: {e.message}")
    except Exception as e:  # noqa: BLE001 (an unexpected validator error fails the check)
        c.check(False, where, f"could not be validated: {type(e).__name__}: {e}")


def main(argv: list[str]) -> int:
    root = Path(argv[1]).resolve() if len(argv) > 1 else Path(__file__).resolve().parents[2]
    k8s = root / "deploy" / "k8s"
    if not (k8s / "base" / "kustomization.yaml").is_file():
        print(f"check.py: no deploy/k8s/base/kustomization.yaml under {root}", file=sys.stderr)
        return 2
    kubectl = os.environ.get("KUBECTL", "kubectl")
    c = Checker()

    metrics_rs = root / "services" / "infer-api" / "src" / "metrics.rs"
    metrics = exported_metrics(metrics_rs) if metrics_rs.is_file() else {}
    c.check(len(metrics) >= 5, "metrics.rs", f"read {len(metrics)} metrics from {metrics_rs}: "
            "the parser no longer understands it")

    example = k8s / "base" / "secret.example.yaml"
    external_keys: set[str] = set()
    if c.check(example.is_file(), "secret.example.yaml", "missing"):
        for doc in yaml.safe_load_all(example.read_text()):
            if doc:
                validate_schema(c, "[base/secret.example.yaml] " + ref(doc), doc)
                if doc.get("kind") == "Secret" and doc["metadata"]["name"] == EXTERNAL_SECRET:
                    external_keys = set(doc.get("stringData") or {}) | set(doc.get("data") or {})
    c.check(bool(external_keys), "secret.example.yaml", f"defines no Secret {EXTERNAL_SECRET!r} with keys")
    kust = yaml.safe_load((k8s / "base" / "kustomization.yaml").read_text()) or {}
    c.check("secret.example.yaml" not in (kust.get("resources") or []), "base/kustomization.yaml",
            "lists secret.example.yaml (an example, never applied)")

    for target in TARGETS:
        t = f"[{target}]"
        try:
            out = subprocess.run([kubectl, "kustomize", str(k8s / target)], capture_output=True,
                                 text=True, check=False)
        except FileNotFoundError:
            print(f"check.py: {kubectl} not found (set $KUBECTL)", file=sys.stderr)
            return 2
        if not c.check(out.returncode == 0, t, f"kubectl kustomize failed: {out.stderr.strip()}"):
            continue
        try:
            docs = [d for d in yaml.safe_load_all(out.stdout) if d]
        except yaml.YAMLError as e:
            c.check(False, t, f"rendered output is not YAML: {e}")
            continue
        names = [ref(d) for d in docs]
        c.check(len(names) == len(set(names)), t, f"objects rendered twice: {names}")
        for d in docs:
            validate_schema(c, f"{t} {ref(d)}", d)
        before = len(c.failures)
        lint(c, target, docs, external_keys, metrics)
        print(f"{target}: {len(docs)} objects, {len(c.failures) - before} lint failure(s)")

    print(f"k8s: {c.passed} passed, {len(c.failures)} failed")
    return 1 if c.failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
