"""The manifests `kustomize build docker/k8s` renders, against the Kubernetes schemas in strict mode
(kubernetes-validate, offline: a misspelt or misplaced field fails) and then against each other and
the image, for what the schemas cannot see and the API server or the kubelet would refuse or silently
get wrong: selectors that select no pods, named ports no container has, an autoscaler or ConfigMap
reference to nothing, quantities Kubernetes cannot parse, a root user, a manifest the kustomization
leaves out. docker/validate.sh runs it:

    python docker/check_k8s.py BUILT.yaml DIR     # DIR: docker/, or a copy of its k8s/ and Dockerfiles

Prints one line per problem (`Kind/name: field: rule, got X`) and exits 1 when there is any.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import kubernetes_validate
import yaml

# A resource.Quantity as the API server parses it (k8s.io/apimachinery/pkg/api/resource).
QUANTITY = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([KMGTPE]i|[numkMGTPE]|[eE][+-]?(\d+(\.\d*)?|\.\d+))?")

Doc = dict[str, Any]


def ref(doc: Doc) -> str:
    return f"{doc['kind']}/{doc['metadata']['name']}"


def pod_templates(docs: list[Doc]) -> Iterator[tuple[Doc, Doc]]:
    """(workload, pod template) for every Deployment."""
    for doc in docs:
        if doc["kind"] == "Deployment":
            yield doc, doc["spec"]["template"]


def containers(template: Doc) -> list[Doc]:
    spec = template["spec"]
    return [*spec.get("initContainers", []), *spec["containers"]]


def selects(match_labels: dict[str, str], template: Doc) -> bool:
    return match_labels.items() <= template["metadata"].get("labels", {}).items()


def image_user(dockerfile: Path) -> tuple[int, int]:
    """The uid and gid of the image's last USER instruction."""
    (*_, user) = re.findall(r"^USER\s+(\d+):(\d+)\s*$", dockerfile.read_text(), re.MULTILINE)
    return int(user[0]), int(user[1])


def check(docs: list[Doc], root: Path) -> list[str]:
    """Every problem; the checks between manifests only once each one matches its schema."""
    return schemas(docs) or [*left_out(docs, root), *pods(docs, root), *references(docs)]


def schemas(docs: list[Doc]) -> list[str]:
    problems = []
    version = kubernetes_validate.latest_version()
    for doc in docs:
        try:
            kubernetes_validate.validate(doc, version, strict=True)
        except kubernetes_validate.ValidationError as err:
            problems.append(f"{ref(doc)}: {'.'.join(map(str, err.path))}: {err.message} (schema {version})")
        except kubernetes_validate.SchemaNotFoundError as err:
            problems.append(f"{ref(doc)}: {err.message}")
    return problems


def left_out(docs: list[Doc], root: Path) -> list[str]:
    """The manifests in k8s/ that the kustomization does not build."""
    problems = []
    built = {(d["kind"], d["metadata"]["name"]) for d in docs}
    for path in sorted((root / "k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc and doc["kind"] != "Kustomization" and (doc["kind"], doc["metadata"]["name"]) not in built:
                problems.append(f"{ref(doc)}: {path.name}: not in the kustomization's build")
    return problems


def pods(docs: list[Doc], root: Path) -> list[str]:
    """Each pod template: its own selectors, ConfigMap names, user, quantities and probe ports."""
    problems = []
    config_maps = {d["metadata"]["name"] for d in docs if d["kind"] == "ConfigMap"}
    uid, gid = image_user(root / "server.Dockerfile")
    for workload, template in pod_templates(docs):
        where = ref(workload)
        match = workload["spec"]["selector"].get("matchLabels", {})
        if not selects(match, template):
            labels = template["metadata"].get("labels", {})
            problems.append(
                f"{where}: spec.selector: must match the pod template's labels {labels}, got {match}"
            )
        spec = template["spec"]
        for i, spread in enumerate(spec.get("topologySpreadConstraints", [])):
            match = spread["labelSelector"].get("matchLabels", {})
            if not selects(match, template):
                problems.append(
                    f"{where}: topologySpreadConstraints[{i}].labelSelector: selects no pods, got {match}"
                )
        security = spec.get("securityContext", {})
        user = f"{security.get('runAsUser')}:{security.get('runAsGroup')}"
        if user != f"{uid}:{gid}":
            rule = f"must be the image's USER {uid}:{gid}"
            problems.append(f"{where}: securityContext.runAsUser:runAsGroup: {rule}, got {user}")
        volume_maps = [v["configMap"]["name"] for v in spec.get("volumes", []) if "configMap" in v]
        for c in containers(template):
            at = f"{where}: container {c['name']}"
            names = [e["configMapRef"]["name"] for e in c.get("envFrom", []) if "configMapRef" in e]
            values = [e["valueFrom"] for e in c.get("env", []) if "valueFrom" in e]
            names += [v["configMapKeyRef"]["name"] for v in values if "configMapKeyRef" in v]
            for name in [*names, *volume_maps]:
                if name not in config_maps:
                    problems.append(f"{at}: ConfigMap reference: no ConfigMap named {name!r} in the build")
            if c.get("securityContext", {}).get("runAsUser", uid) == 0:
                problems.append(f"{at}: securityContext.runAsUser: must not be root, got 0")
            for part, quantities in c.get("resources", {}).items():
                for resource, value in quantities.items():
                    if not QUANTITY.fullmatch(str(value)):
                        field = f"resources.{part}.{resource}"
                        problems.append(f"{at}: {field}: not a Kubernetes quantity, got {value!r}")
            port_names = {p["name"] for p in c.get("ports", []) if "name" in p}
            for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
                port = c.get(probe, {}).get("httpGet", {}).get("port")
                if isinstance(port, str) and port not in port_names:
                    problems.append(f"{at}: {probe}.httpGet.port: no container port named {port!r}")
    return problems


def references(docs: list[Doc]) -> list[str]:
    """What points at the pods: the autoscaler's target, the Services' and budget's selectors and
    the Services' target ports."""
    problems = []
    templates = list(pod_templates(docs))
    deployments = {(d["apiVersion"], d["kind"], d["metadata"]["name"]) for d, _ in templates}
    for doc in docs:
        where = ref(doc)
        if doc["kind"] == "HorizontalPodAutoscaler":
            target = doc["spec"]["scaleTargetRef"]
            if (target.get("apiVersion"), target["kind"], target["name"]) not in deployments:
                problems.append(
                    f"{where}: spec.scaleTargetRef: no such Deployment in the build, got {target}"
                )
        if doc["kind"] not in ("Service", "PodDisruptionBudget"):
            continue
        selector = doc["spec"].get("selector", {})
        match = selector.get("matchLabels", {}) if doc["kind"] == "PodDisruptionBudget" else selector
        chosen = [t for _, t in templates if selects(match, t)]
        if not chosen:
            problems.append(f"{where}: spec.selector: selects no pods, got {match}")
        for i, port in enumerate(doc["spec"].get("ports", []) if doc["kind"] == "Service" else []):
            target = port.get("targetPort", port["port"])
            have = {p.get("name") if isinstance(target, str) else p["containerPort"]
                    for t in chosen for c in containers(t) for p in c.get("ports", [])}  # fmt: skip
            if chosen and target not in have:
                rule = f"no container port {target!r} in the pods it selects"
                problems.append(f"{where}: spec.ports[{i}].targetPort: {rule}")
    return problems


def main() -> int:
    built, root = Path(sys.argv[1]), Path(sys.argv[2])
    docs = [d for d in yaml.safe_load_all(built.read_text()) if d]
    problems = check(docs, root)
    for problem in problems:
        print(f"check_k8s: {problem}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
