#!/usr/bin/env python3
"""Renders a kustomization of this folder without kubectl, and checks the deployment rules.

    render.py DIR                 print the rendered manifests (YAML, one document each)
    render.py --check FILE...     check rendered manifests against the rules below
    render.py --compare A B       exit 1 unless two renderings hold the same objects

Only the kustomize features these manifests use are implemented: `resources` (files,
multi-document files, and folders with a kustomization.yaml, recursively), `namespace`,
`images` (newName/newTag on containers and initContainers) and `patches` with `path`
(strategic merge: maps merge, lists of named items merge by name, other lists and
values replace; the target is the patch's kind and metadata.name). scripts/lint-deploy
renders with it and, where `kubectl kustomize` exists, checks both renderings agree.

The rules (--check): every pod template runs as non-root with a read-only root filesystem,
no privilege escalation, all capabilities dropped, and CPU/memory requests and limits;
Deployments have a startup probe, readiness on /readyz, liveness on /healthz, and a
terminationGracePeriodSeconds above FLOWDEPTH_DRAIN_TIMEOUT_S plus the preStop pause;
Services name an appProtocol on every port; an Indexed Job passes
$(JOB_COMPLETION_INDEX) to --shard and has as many completions as FLOWDEPTH_EVAL_SHARDS.
"""

import copy
import os
import sys

import yaml

CLUSTER_SCOPED = {"Namespace", "ClusterRole", "ClusterRoleBinding", "PersistentVolume", "StorageClass", "CustomResourceDefinition", "PriorityClass"}


def load_docs(path):
    with open(path, encoding="utf-8") as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


def kustomization_file(folder):
    for name in ("kustomization.yaml", "kustomization.yml", "Kustomization"):
        p = os.path.join(folder, name)
        if os.path.isfile(p):
            return p
    raise SystemExit(f"render: no kustomization.yaml in {folder}")


def merge(base, patch):
    """Strategic merge of `patch` into `base` (see the module doc)."""
    if isinstance(base, dict) and isinstance(patch, dict):
        out = dict(base)
        for k, v in patch.items():
            if v is None:
                out.pop(k, None)
            elif k in out:
                out[k] = merge(out[k], v)
            else:
                out[k] = copy.deepcopy(v)
        return out
    named = lambda items: isinstance(items, list) and items and all(isinstance(i, dict) and "name" in i for i in items)
    if named(base) and named(patch):
        out = [copy.deepcopy(i) for i in base]
        for item in patch:
            for k, existing in enumerate(out):
                if existing["name"] == item["name"]:
                    out[k] = merge(existing, item)
                    break
            else:
                out.append(copy.deepcopy(item))
        return out
    return copy.deepcopy(patch)


def set_images(node, images):
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("containers", "initContainers") and isinstance(value, list):
                for c in value:
                    image = c.get("image", "")
                    name = image.split("@")[0].rsplit(":", 1)[0] if ":" in image.split("/")[-1] else image.split("@")[0]
                    for rule in images:
                        if rule["name"] == name:
                            new = rule.get("newName", name)
                            if "digest" in rule:
                                c["image"] = f"{new}@{rule['digest']}"
                            else:
                                tag = rule.get("newTag", image[len(name) + 1:] if image.startswith(name + ":") else None)
                                c["image"] = f"{new}:{tag}" if tag else new
            else:
                set_images(value, images)
    elif isinstance(node, list):
        for v in node:
            set_images(v, images)


def render(folder):
    k = load_docs(kustomization_file(folder))[0]
    unknown = set(k) - {"apiVersion", "kind", "resources", "namespace", "images", "patches"}
    if unknown:
        raise SystemExit(f"render: {folder}: kustomization fields {sorted(unknown)} are not supported by this renderer")
    objects = []
    for res in k.get("resources", []):
        path = os.path.normpath(os.path.join(folder, res))
        objects.extend(render(path) if os.path.isdir(path) else load_docs(path))
    for p in k.get("patches", []):
        if set(p) != {"path"}:
            raise SystemExit(f"render: {folder}: only `patches: - path: FILE` is supported")
        for patch in load_docs(os.path.join(folder, p["path"])):
            key = (patch["kind"], patch["metadata"]["name"])
            hits = [i for i, o in enumerate(objects) if (o["kind"], o["metadata"]["name"]) == key]
            if len(hits) != 1:
                raise SystemExit(f"render: {folder}: patch {p['path']} targets {key}, found {len(hits)}")
            objects[hits[0]] = merge(objects[hits[0]], patch)
    if "namespace" in k:
        for o in objects:
            if o["kind"] not in CLUSTER_SCOPED:
                o.setdefault("metadata", {})["namespace"] = k["namespace"]
    if "images" in k:
        for o in objects:
            set_images(o, k["images"])
    return objects


def key(o):
    return (o["kind"], o["metadata"].get("namespace", ""), o["metadata"]["name"])


def pod_templates(o):
    spec = o.get("spec", {})
    if o["kind"] in ("Deployment", "StatefulSet", "DaemonSet", "Job"):
        yield spec["template"]
    elif o["kind"] == "CronJob":
        yield spec["jobTemplate"]["spec"]["template"]


def check(objects):
    errors = []
    by_key = {(o["kind"], o["metadata"]["name"]): o for o in objects}

    def env_of(container):
        env = {}
        for src in container.get("envFrom", []):
            ref = src.get("configMapRef", {}).get("name")
            cm = by_key.get(("ConfigMap", ref))
            if cm:
                env.update(cm.get("data", {}))
        for e in container.get("env", []):
            if "value" in e:
                env[e["name"]] = e["value"]
        return env

    for o in objects:
        name = f"{o['kind']}/{o['metadata']['name']}"
        for t in pod_templates(o):
            pod = t["spec"]
            psc = pod.get("securityContext", {})
            for c in pod.get("containers", []) + pod.get("initContainers", []):
                where = f"{name} container {c['name']}"
                sc = c.get("securityContext", {})
                if not (sc.get("runAsNonRoot", psc.get("runAsNonRoot")) and (sc.get("runAsUser", psc.get("runAsUser", 0)) or 0) > 0):
                    errors.append(f"{where}: must run as a non-root user (runAsNonRoot and runAsUser > 0)")
                if sc.get("readOnlyRootFilesystem") is not True:
                    errors.append(f"{where}: readOnlyRootFilesystem must be true")
                if sc.get("allowPrivilegeEscalation") is not False:
                    errors.append(f"{where}: allowPrivilegeEscalation must be false")
                if "ALL" not in sc.get("capabilities", {}).get("drop", []):
                    errors.append(f"{where}: capabilities must drop ALL")
                res = c.get("resources", {})
                for part in ("requests", "limits"):
                    for r in ("cpu", "memory"):
                        if r not in res.get(part, {}):
                            errors.append(f"{where}: no {part}.{r}")
                if o["kind"] == "Deployment":
                    path = lambda probe: c.get(probe, {}).get("httpGet", {}).get("path")
                    if path("readinessProbe") != "/readyz":
                        errors.append(f"{where}: readinessProbe must GET /readyz")
                    if path("livenessProbe") != "/healthz":
                        errors.append(f"{where}: livenessProbe must GET /healthz")
                    if "startupProbe" not in c:
                        errors.append(f"{where}: no startupProbe (model warm-up)")
                    drain = int(env_of(c).get("FLOWDEPTH_DRAIN_TIMEOUT_S", 30))
                    pause = c.get("lifecycle", {}).get("preStop", {}).get("sleep", {}).get("seconds", 0)
                    grace = pod.get("terminationGracePeriodSeconds", 30)
                    if grace <= drain + pause:
                        errors.append(f"{where}: terminationGracePeriodSeconds {grace} must exceed the drain timeout {drain} + preStop {pause}")
                if o["kind"] == "Job" and o["spec"].get("completionMode") == "Indexed":
                    args = " ".join(c.get("args", []))
                    if "--shard $(JOB_COMPLETION_INDEX)/" not in args:
                        errors.append(f"{where}: an Indexed Job must pass --shard $(JOB_COMPLETION_INDEX)/N")
                    shards = env_of(c).get("FLOWDEPTH_EVAL_SHARDS")
                    if shards is None or int(shards) != o["spec"].get("completions"):
                        errors.append(f"{where}: completions {o['spec'].get('completions')} but FLOWDEPTH_EVAL_SHARDS {shards}")
        if o["kind"] == "Service":
            for p in o["spec"].get("ports", []):
                if not p.get("appProtocol"):
                    errors.append(f"{name}: port {p.get('name')} has no appProtocol")
    return errors


def main(argv):
    if len(argv) == 1 and not argv[0].startswith("--"):
        sys.stdout.write(yaml.safe_dump_all(render(argv[0]), sort_keys=False))
        return 0
    if argv and argv[0] == "--check":
        objects = [o for f in argv[1:] for o in load_docs(f)]
        errors = check(objects)
        for e in errors:
            print(f"render.py --check: {e}", file=sys.stderr)
        return 1 if errors else 0
    if len(argv) == 3 and argv[0] == "--compare":
        a, b = ({key(o): o for o in load_docs(f)} for f in argv[1:])
        if a == b:
            return 0
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                print(f"render.py --compare: {k} differs between {argv[1]} and {argv[2]}", file=sys.stderr)
        return 1
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
