"""The deployment files (docker/, .dockerignore). This machine has no Docker engine and no cluster,
so the images are not built here. Instead: docker/validate.sh (kustomize, the strict Kubernetes
schemas and the references between the manifests, compose's loader, hadolint) on the files and on
broken copies of them, every `PEPNET_*` name and value through `ServerSettings`, the ports, probe
paths and health check against a real server, the build context replayed into a wheel, and that
wheel installed with only `[serve]` into a fresh venv that has no torch and serves."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import runpy
import shutil
import signal
import socket
import subprocess
import sys
import tomllib
import urllib.error
import urllib.request
import zipfile
from pathlib import Path
from typing import Any

import pytest
import yaml
from dockerfile_parse import DockerfileParser
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from pepnet.server.settings import ServerSettings

ROOT = Path(__file__).parent.parent
DOCKER = ROOT / "docker"
DOCKERFILES = {"server": DOCKER / "server.Dockerfile", "train": DOCKER / "train.Dockerfile"}
BIN = Path(sys.executable).parent
MODEL = "pepnet/assets/pepnet-tiny.onnx"  # the bundled model, BUNDLED_MODEL of the installed package
SETTINGS = {f"PEPNET_{name.upper()}": name for name in ServerSettings.model_fields}


def instructions(dockerfile: Path, kind: str | None = None) -> list[str]:
    found = DockerfileParser(str(dockerfile)).structure
    return [i["value"] for i in found if kind is None or i["instruction"] == kind]


def manifests() -> dict[tuple[str, str], dict[str, Any]]:
    docs = {}
    for path in sorted((DOCKER / "k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            docs[doc["kind"], doc["metadata"]["name"] if "metadata" in doc else path.name] = doc
    return docs


def compose_server() -> dict[str, Any]:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]["server"]


def pod_spec() -> dict[str, Any]:
    return manifests()["Deployment", "pepnet"]["spec"]["template"]["spec"]


def container() -> dict[str, Any]:
    (c,) = pod_spec()["containers"]
    return c


def compose_env() -> dict[str, str]:
    return compose_server()["environment"]


def k8s_env() -> dict[str, str]:
    """The ConfigMap's data: the KEY=VALUE lines of the env file its generator reads."""
    (generator,) = manifests()["Kustomization", "kustomization.yaml"]["configMapGenerator"]
    (env_file,) = generator["envs"]
    lines = (DOCKER / "k8s" / env_file).read_text().splitlines()
    return dict(line.split("=", 1) for line in lines if line and not line.startswith("#"))


def settings_from(env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> ServerSettings:
    """The settings the server builds from this environment (and no other PEPNET_* variable)."""
    for name in SETTINGS:
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return ServerSettings()


def seconds(duration: str) -> float:
    """A Compose duration such as 25s, 1m30s or 500ms."""
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|h|m|s)", duration)
    assert parts and "".join(n + u for n, u in parts) == duration, f"not a duration: {duration!r}"
    return sum(float(n) * {"h": 3600, "m": 60, "s": 1, "ms": 0.001}[u] for n, u in parts)


# --- the validators: docker/validate.sh on the files, and on copies with one mistake each ---


def validate(root: Path) -> subprocess.CompletedProcess[str]:
    script = DOCKER / "validate.sh"
    env = {**os.environ, "PYTHON": sys.executable}  # its check_k8s.py and hadolint from this venv
    return subprocess.run(["bash", script, root], capture_output=True, text=True, env=env, timeout=900)


@pytest.mark.timeout(900)  # the first run builds docker/validate/ (Go), about 2 to 7 minutes
def test_the_validators_accept_the_deployment_files():
    out = validate(DOCKER)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "strict schemas and references ok" in out.stdout and "hadolint ok" in out.stdout


# (file, text, its replacement, what docker/validate.sh says): the schemas alone let the first seven
# and the ConfigMap name through; each validator has one of its own.
BROKEN = {
    "memory unit": ("k8s/deployment.yaml", "memory: 512Mi", "memory: 512MiB", "quantity, got '512MiB'"),
    "target port": ("k8s/service.yaml", "targetPort: grpc", "targetPort: grcp", "no container port 'grcp'"),
    "autoscaler target": ("k8s/hpa.yaml", "    name: pepnet\n", "    name: pepent\n", "no such Deployment"),
    "disruption budget": (
        "k8s/pdb.yaml", "      app.kubernetes.io/name: pepnet", "      app.kubernetes.io/name: pepent",
        "PodDisruptionBudget/pepnet: spec.selector: selects no pods",
    ),
    "root user": ("k8s/deployment.yaml", "runAsUser: 10001", "runAsUser: 0", "USER 10001:10001, got 0:10001"),
    "left out": ("k8s/kustomization.yaml", "  - pdb.yaml\n", "", "pdb.yaml: not in the kustomization"),
    "deployment selector": (
        "k8s/deployment.yaml", "      app.kubernetes.io/name: pepnet\n  strategy:",
        "      app.kubernetes.io/name: pepnet\n      app.kubernetes.io/component: api\n  strategy:",
        "Deployment/pepnet: spec.selector: must match the pod template's labels",
    ),
    "config map": ("k8s/deployment.yaml", "name: pepnet-config", "name: pepnet-conf", "named 'pepnet-conf'"),
    "misspelt field": ("k8s/deployment.yaml", "imagePullPolicy:", "imagePulPolicy:", "'imagePulPolicy' was"),
    "compose key": ("compose.yaml", "restart: unless-stopped", "restarts: unless-stopped", "restarts"),
    "root image": ("train.Dockerfile", "USER 10001:10001", "USER root", "DL3002"),
}  # fmt: skip


@pytest.mark.parametrize("name", BROKEN)
def test_the_validators_refuse_a_broken_copy(name: str, tmp_path: Path):
    path, text, replacement, said = BROKEN[name]
    shutil.copytree(DOCKER / "k8s", tmp_path / "k8s")
    for file in ("compose.yaml", "server.Dockerfile", "train.Dockerfile"):
        shutil.copy(DOCKER / file, tmp_path / file)
    original = (tmp_path / path).read_text()
    assert text in original, f"{path} no longer holds {text!r}: update BROKEN"
    (tmp_path / path).write_text(original.replace(text, replacement, 1))
    out = validate(tmp_path)
    assert out.returncode != 0 and said in out.stderr + out.stdout, out.stdout + out.stderr


def test_the_config_map_is_generated_with_a_hash_and_the_replicas_spread():
    """A changed setting must change the pod template (a new ConfigMap name), or the pods keep the old
    values; the replicas must not all land on one node."""
    (generator,) = manifests()["Kustomization", "kustomization.yaml"]["configMapGenerator"]
    assert generator["name"] == "pepnet-config" and "disableNameSuffixHash" not in generator.get(
        "options", {}
    )
    assert [e["configMapRef"]["name"] for e in container()["envFrom"]] == ["pepnet-config"]
    spread = {c["topologyKey"] for c in pod_spec()["topologySpreadConstraints"]}
    assert "kubernetes.io/hostname" in spread


# --- settings: names, values, ports, probe paths ---


def test_every_pepnet_variable_named_in_the_deployment_files_is_a_server_setting(monkeypatch):
    files = [*DOCKER.rglob("*"), ROOT / ".dockerignore", ROOT / "docs" / "DEPLOY.md"]
    named = {}
    for path in files:
        if path.is_file() and "__pycache__" not in path.parts:
            for name in re.findall(r"PEPNET_[A-Z0-9_]*[A-Z0-9]", path.read_text()):
                named.setdefault(name, path.relative_to(ROOT))
    unknown = {name: str(path) for name, path in named.items() if name not in SETTINGS}
    assert not unknown, f"not fields of ServerSettings: {unknown}"
    env_names = [*compose_env(), *k8s_env(), *(e["name"] for e in container()["env"])]
    assert len(env_names) >= 10 and set(env_names) <= set(SETTINGS)
    # every value is one the server accepts, and the server reads it from the environment
    for env in (compose_env(), k8s_env()):
        with monkeypatch.context() as m:
            from_env = settings_from(env, m)
        assert from_env == ServerSettings(**{SETTINGS[k]: v for k, v in env.items()})
        assert from_env != ServerSettings()


def test_ports_match_the_server_settings(monkeypatch):
    defaults = ServerSettings.model_fields
    expose = {int(p) for p in " ".join(instructions(DOCKERFILES["server"], "EXPOSE")).split()}
    assert expose == {defaults["http_port"].default, defaults["grpc_port"].default}

    s = settings_from(compose_env(), monkeypatch)
    published = {int(p.rsplit(":", 1)[1]) for p in compose_server()["ports"]}
    assert published == {s.http_port, s.grpc_port}
    # authentication is off by default, so the ports are published on loopback unless asked
    assert all(p.startswith("${PUBLISH_ADDRESS:-127.0.0.1}:") for p in compose_server()["ports"])

    s = settings_from(k8s_env(), monkeypatch)
    ports = {p["name"]: p["containerPort"] for p in container()["ports"]}
    assert ports == {"http": s.http_port, "grpc": s.grpc_port}
    for kind_name, doc in manifests().items():
        if kind_name[0] == "Service":
            assert {p["targetPort"] for p in doc["spec"]["ports"]} <= set(ports), kind_name
    annotations = manifests()["Deployment", "pepnet"]["spec"]["template"]["metadata"]["annotations"]
    assert int(annotations["prometheus.io/port"]) == s.http_port
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container()[probe]["httpGet"]["port"] == "http"

    healthcheck = runpy.run_path(str(DOCKER / "healthcheck.py"))
    assert int(healthcheck["DEFAULT_HTTP_PORT"]) == defaults["http_port"].default
    assert healthcheck["READY_PATH"] == container()["readinessProbe"]["httpGet"]["path"]


def _get(url: str, token: str | None = None) -> tuple[int, str]:
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def _healthcheck(port: int, python: Path = Path(sys.executable), **env: str) -> int:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("PEPNET_")}
    clean |= {"PEPNET_HTTP_PORT": str(port), **env}
    script = DOCKER / "healthcheck.py"
    return subprocess.run([python, script], env=clean, capture_output=True, timeout=30).returncode


def test_probes_metrics_and_the_health_check_against_a_real_server(monkeypatch):
    from server_support import ServerThread

    ready = container()["readinessProbe"]["httpGet"]["path"]
    started = container()["startupProbe"]["httpGet"]["path"]
    live = container()["livenessProbe"]["httpGet"]["path"]
    scrape = manifests()["Deployment", "pepnet"]["spec"]["template"]["metadata"]["annotations"]
    assert compose_server()["healthcheck"]["test"] == ["CMD", "python", "/opt/pepnet/healthcheck.py"]
    (docker_check,) = instructions(DOCKERFILES["server"], "HEALTHCHECK")
    assert docker_check.endswith('CMD ["python", "/opt/pepnet/healthcheck.py"]')
    for env in (compose_env(), k8s_env()):  # probes and scrapes need no token
        with monkeypatch.context() as m:
            s = settings_from(env, m)
        assert s.auth_open_health and s.auth_open_metrics

    server = ServerThread(load=False, auth_token="probe-token")
    try:
        port = server.server.http_port
        assert _get(server.url + ready)[0] == 503  # loading: not ready, but alive
        assert _get(server.url + started)[0] == 503  # and not started: liveness waits
        assert _get(server.url + live)[0] == 200
        assert _healthcheck(port) == 1
        server.call(server.server.load())
        assert _get(server.url + ready)[0] == 200
        assert _get(server.url + started)[0] == 200
        status, text = _get(server.url + scrape["prometheus.io/path"])
        assert status == 200 and "pepnet_ready 1.0" in text
        assert _healthcheck(port) == 0
        assert _get(server.url + "/v1/model")[0] == 401  # the token guards the rest
    finally:
        server.stop()
    assert _healthcheck(port) == 1  # nothing listens

    closed = ServerThread(auth_token="probe-token", auth_open_health=False)
    try:
        port = closed.server.http_port
        assert _healthcheck(port) == 1
        assert _healthcheck(port, PEPNET_AUTH_TOKEN="probe-token") == 0
    finally:
        closed.stop()


def test_stop_grace_periods_cover_the_drain(monkeypatch):
    """The engine's drain takes shutdown_delay_s + grace_period_s (server/runner.py); the
    orchestrator's SIGKILL must come later, with room for the batcher's last batch."""
    (stop,) = instructions(DOCKERFILES["server"], "STOPSIGNAL")
    assert stop == "SIGTERM" and compose_server()["stop_signal"] == "SIGTERM"

    s = settings_from(compose_env(), monkeypatch)
    assert seconds(compose_server()["stop_grace_period"]) >= s.shutdown_delay_s + s.grace_period_s + 5

    s = settings_from(k8s_env(), monkeypatch)
    command = container()["lifecycle"]["preStop"]["exec"]["command"]
    assert command[0] == "sleep" and len(command) == 2
    drain = float(command[1]) + s.shutdown_delay_s + s.grace_period_s
    assert pod_spec()["terminationGracePeriodSeconds"] >= drain + 5


def test_threads_resources_and_security(monkeypatch):
    limits = compose_server()["deploy"]["resources"]["limits"]
    assert 1 <= settings_from(compose_env(), monkeypatch).intra_op_threads <= float(limits["cpus"])
    resources = container()["resources"]
    assert 1 <= settings_from(k8s_env(), monkeypatch).intra_op_threads <= float(resources["limits"]["cpu"])
    assert {"cpu", "memory"} <= set(resources["requests"])  # the HPA's utilisation needs the request

    hpa = manifests()["HorizontalPodAutoscaler", "pepnet"]["spec"]
    assert hpa["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "pepnet"}
    assert "replicas" not in manifests()["Deployment", "pepnet"]["spec"]  # the HPA owns the count

    (user,) = instructions(DOCKERFILES["server"], "USER")
    uid, gid = (int(x) for x in user.split(":"))
    pod, box = pod_spec()["securityContext"], container()["securityContext"]
    assert pod["runAsNonRoot"] and (pod["runAsUser"], pod["runAsGroup"]) == (uid, gid) and uid != 0
    assert box["readOnlyRootFilesystem"] and not box["allowPrivilegeEscalation"]
    assert box["capabilities"]["drop"] == ["ALL"]
    assert {m["mountPath"] for m in container()["volumeMounts"]} == {"/tmp"}
    (tmp,) = pod_spec()["volumes"]
    assert tmp["emptyDir"] == {"medium": "Memory", "sizeLimit": "64Mi"}
    assert compose_server()["read_only"] and compose_server()["tmpfs"] == ["/tmp:size=64m"]  # 64 MiB too

    # the token comes from a Secret or an env file, never from a committed value
    (token,) = [e for e in container()["env"] if e["name"] == "PEPNET_AUTH_TOKEN"]
    assert set(token) == {"name", "valueFrom"} and "secretKeyRef" in token["valueFrom"]
    assert "PEPNET_AUTH_TOKEN" not in compose_env() and "PEPNET_AUTH_TOKEN" not in k8s_env()
    assert compose_server()["env_file"] == [{"path": "pepnet.env", "required": False}]


# --- the build context and what the server image installs ---


def pattern_regex(pattern: str) -> re.Pattern[str]:
    """A .dockerignore pattern: `*` and `?` within one path element, `**` across any number."""
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] in "*?":
            out, i = out + ("[^/]*" if pattern[i] == "*" else "[^/]"), i + 1
        elif pattern[i] == "[":
            end = pattern.index("]", i)
            out, i = out + pattern[i : end + 1], end + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out + r"\Z")


def ignored(path: str, patterns: list[str]) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parents decides."""
    parts = path.split("/")
    excluded = False
    for pattern in patterns:
        regex = pattern_regex(pattern.removeprefix("!").strip("/"))
        if any(regex.match("/".join(parts[:i])) for i in range(1, len(parts) + 1)):
            excluded = not pattern.startswith("!")
    return excluded


def dockerignore() -> list[str]:
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    return [line.strip() for line in lines if line.strip() and not line.startswith("#")]


def context_files() -> list[str]:
    """The files `docker build .` sends: the project's files (git's view plus the bundled model)."""
    tracked = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    files = {*tracked, MODEL}
    patterns = dockerignore()
    return sorted(f for f in files if (ROOT / f).is_file() and not ignored(f, patterns))


def test_dockerignore_keeps_out_what_the_images_must_not_hold():
    patterns = dockerignore()
    kept_out = [".venv/bin/python", ".git/config", "data/ijrr/x.txt", "runs/a/best.pt", "docker/pepnet.env"]
    kept_out += ["tests/test_deploy.py", "server/__pycache__/rest.cpython-311.pyc", "docs/DEPLOY.md"]
    for path in kept_out:
        assert ignored(path, patterns), path
    for path in ("pyproject.toml", "server/proto_gen/pose_service_pb2.py", "model/data/ijrr.py"):
        assert not ignored(path, patterns), path


def copies(dockerfile: Path) -> list[tuple[list[str], str]]:
    found = []
    for value in instructions(dockerfile, "COPY"):
        *sources, dest = value.split()
        if not sources[0].startswith("--from="):
            found.append((sources, dest))
    return found


def test_every_copy_source_exists_and_reaches_the_build_context():
    context = context_files()
    for dockerfile in DOCKERFILES.values():
        for sources, _ in copies(dockerfile):
            for source in sources:
                assert (ROOT / source).exists(), f"{dockerfile.name}: COPY {source}: no such path"
                inside = [f for f in context if f == source or f.startswith(source.rstrip("/") + "/")]
                assert inside, f"{dockerfile.name}: COPY {source}: excluded by .dockerignore"
    assert MODEL in context, f"{MODEL}: the bundled model is missing or excluded by .dockerignore"


@pytest.fixture(scope="module")
def image_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The build stage replayed: its COPY instructions from the build context, then `pip wheel`."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheels")
    context = context_files()
    for sources, dest in copies(DOCKERFILES["server"]):
        if dest.startswith("/"):
            continue  # the scripts copied next to the venv, not part of the wheel
        for source in sources:  # a file goes into dest/, a folder's contents too
            base = source.rstrip("/")
            for f in (f for f in context if f == base or f.startswith(base + "/")):
                target = src / dest / (Path(f).name if f == base else Path(f).relative_to(base))
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes((ROOT / f).read_bytes())
    wheel = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", out, src]
    built = subprocess.run(wheel, capture_output=True, text=True, cwd=src)
    assert built.returncode == 0, built.stderr
    (path,) = out.glob("pepnet-*.whl")
    return path


def test_the_build_context_makes_a_wheel_with_the_server_and_the_bundled_model(image_wheel):
    names = set(zipfile.ZipFile(image_wheel).namelist())
    # one distribution: the top-level folders are sub-packages of pepnet, never packages of their own
    assert not [n for n in names if n.split("/")[0] in {"model", "export", "server", "tests"}]
    assert "pepnet/model/pepnet.py" in names and "pepnet/events.py" in names
    for name in ("pepnet/assets/pepnet-tiny.onnx", "pepnet/server/runner.py", "pepnet/cli.py",
                 "pepnet/server/proto_gen/pose_service_pb2.py", "pepnet/model/config.py"):  # fmt: skip
        assert name in names
    model = zipfile.ZipFile(image_wheel).read("pepnet/assets/pepnet-tiny.onnx")
    assert model == (ROOT / MODEL).read_bytes()


def test_the_server_image_installs_only_the_serve_extra():
    runs = instructions(DOCKERFILES["server"], "RUN")
    installs = [r for r in runs if re.search(r"\bpip\b.*\binstall\b", r)]
    extras = {e for r in installs for e in re.findall(r"pepnet-\*\.whl\)\[([^\]]*)\]", r)}
    assert len(installs) == 1 and extras == {"serve"}, installs
    # into a venv without pip or setuptools, checked with --image (no installers, no onnx)
    assert "venv --without-pip /opt/venv" in installs[0] and "--python /opt/venv/bin/python" in installs[0]
    assert any("/opt/pepnet/check_image.py --image" in r for r in runs)
    assert not [r for r in runs if re.search(r"torch|cuda|nvidia|\[train|\[dev", r)]
    assert any("/opt/pepnet/check_image.py" in r for r in runs)  # the build fails when torch got in
    (entrypoint,) = instructions(DOCKERFILES["server"], "ENTRYPOINT")
    assert json.loads(entrypoint) == ["pepnet", "serve", "--host", "0.0.0.0"]

    train = " ".join(instructions(DOCKERFILES["train"], "RUN"))
    assert "[train]" in train and "[serve]" not in train
    # the torch index is a build argument (a mirror, or pip's own index when empty), never hard-coded
    args = instructions(DOCKERFILES["train"], "ARG")
    assert "TORCH=cpu" in args and "TORCH_INDEX_URL=https://download.pytorch.org/whl/${TORCH}" in args
    assert {"PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL"} <= set(args)
    assert '${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "torch==${TORCH_VERSION}"' in train
    assert "download.pytorch.org" not in train


def test_the_training_image_installs_its_dependencies_before_the_sources():
    """A code change must not download torch again: the dependencies come from pyproject.toml alone,
    in a layer before the first source COPY, with pip's cache on a build cache mount; torch is pinned
    to a release that `[train]` accepts."""
    steps = [(i["instruction"], i["value"]) for i in DockerfileParser(str(DOCKERFILES["train"])).structure]
    (deps,) = [n for n, (kind, value) in enumerate(steps) if kind == "RUN" and "torch==" in value]
    first_source = steps.index(("COPY", "pepnet/ pepnet/"))
    assert [v for k, v in steps[:deps] if k == "COPY"] == ["pyproject.toml ./"] and deps < first_source
    assert steps[deps][1].startswith("--mount=type=cache,target=/root/.cache/pip ")
    (pin,) = [
        a.split("=", 1)[1]
        for a in instructions(DOCKERFILES["train"], "ARG")
        if a.startswith("TORCH_VERSION=")
    ]
    train = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["train"]
    (torch,) = [Requirement(r) for r in train if canonicalize_name(Requirement(r).name) == "torch"]
    assert torch.specifier.contains(pin), (pin, str(torch.specifier))


def closure(extra: str) -> set[str]:
    """The installed distributions that `pepnet[extra]` pulls in, extras followed (pyproject.toml
    for pepnet itself, installed metadata below it)."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    todo = [Requirement(r) for r in project["dependencies"] + project["optional-dependencies"][extra]]
    seen: set[tuple[str, str]] = set()  # (distribution, extra), "" for its plain requirements
    while todo:
        req = todo.pop()
        name = canonicalize_name(req.name)
        wanted = {"", *req.extras} - {e for n, e in seen if n == name}
        if not wanted:
            continue
        seen |= {(name, e) for e in wanted}
        for line in importlib.metadata.distribution(name).requires or []:
            sub = Requirement(line)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in wanted):
                todo.append(sub)
    return {name for name, _ in seen}


def test_the_serve_extras_dependency_closure_holds_no_torch():
    serve = closure("serve")
    assert {"onnxruntime", "grpcio", "fastapi", "uvicorn", "httptools", "pydantic-core"} <= serve
    # what the server does not import stays out of the image (docs/DEPLOY.md, Image size)
    assert not serve & {"onnx", "uvloop", "watchfiles", "websockets"}
    assert not {n for n in serve if n in {"torch", "triton"} or n.startswith("nvidia-")}
    assert "torch" in closure("train")  # the same walk finds torch where it is


def test_the_image_check_fails_where_torch_is_installed():
    out = subprocess.run([sys.executable, DOCKER / "check_image.py"], capture_output=True, text=True)
    assert out.returncode == 1 and "torch: installed" in out.stdout, out.stdout + out.stderr


def _registry_reachable() -> bool:
    try:
        socket.create_connection(("pypi.org", 443), timeout=3).close()
        return True
    except OSError:
        return False


@pytest.mark.network
@pytest.mark.slow
def test_a_fresh_venv_with_only_serve_has_no_torch_and_serves(image_wheel, tmp_path):
    """What the server image holds, in a venv without the system's packages: the wheel of the build
    context with `[serve]` from the package registry (about 15 s)."""
    if not _registry_reachable():
        pytest.skip("pypi.org unreachable: cannot install pepnet[serve] into a fresh venv")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", venv], check=True)
    python = venv / "bin" / "python"
    install = [python, "-m", "pip", "install", "-q", "--disable-pip-version-check", f"{image_wheel}[serve]"]
    subprocess.run(install, check=True, capture_output=True, timeout=240)

    check = subprocess.run([python, DOCKER / "check_image.py"], capture_output=True, text=True, cwd=tmp_path)
    assert check.returncode == 0, check.stdout + check.stderr
    no_torch = subprocess.run([python, "-c", "import torch"], capture_output=True, text=True, cwd=tmp_path)
    assert no_torch.returncode == 1 and "No module named 'torch'" in no_torch.stderr
    pepnet = venv / "bin" / "pepnet"
    helped = subprocess.run([pepnet, "serve", "--help"], capture_output=True, text=True, cwd=tmp_path)
    assert helped.returncode == 0 and "--grpc-port" in helped.stdout

    env = {k: v for k, v in os.environ.items() if not k.startswith("PEPNET_")}
    env |= {"PEPNET_HTTP_PORT": "0", "PEPNET_GRPC_PORT": "0", "PEPNET_INTRA_OP_THREADS": "1"}
    cmd = [pepnet, "serve", "--host", "127.0.0.1"]  # the image's entry point, on loopback
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        assert proc.stderr is not None
        lines: list[dict[str, Any]] = [{"msg": "no output"}]
        for raw in proc.stderr:  # JSON log lines until the model is loaded, or start-up failed
            lines.append(json.loads(raw) if raw.startswith("{") else {"msg": raw.rstrip()})
            if lines[-1]["msg"] in ("ready", "cannot serve"):
                break
        assert lines[-1]["msg"] == "ready", lines
        assert lines[-1]["model"].startswith(str(venv))  # the bundled model of the installed wheel
        (listening,) = [line for line in lines if line["msg"] == "listening"]
        assert _healthcheck(listening["http_port"], python) == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_the_server_reads_model_metadata_without_onnx():
    """The image has no `onnx` package: the metadata comes from the file's protobuf fields."""
    code = (
        "import sys; sys.modules['onnx'] = None\n"  # `import onnx` now raises ImportError
        "from pepnet import BUNDLED_MODEL\n"
        "from pepnet.server.model import inspect\n"
        "metadata, sha = inspect(BUNDLED_MODEL)\n"
        "print(metadata.variant, metadata.num_points, sys.modules['onnx'] is not None)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["pepnet-tiny", "1024", "False"]


def test_the_health_check_follows_the_port_however_it_was_set(tmp_path, monkeypatch):
    """`docker run IMAGE --http-port N`: the flag reaches `pepnet serve` (PID 1, or a child of an
    init), not the environment; the health check reads the server's command line."""
    check = runpy.run_path(str(DOCKER / "healthcheck.py"))
    proc = tmp_path / "proc"

    def process(pid: str, *argv: str, children: str = "") -> None:
        (proc / pid / "task" / pid).mkdir(parents=True)
        (proc / pid / "cmdline").write_bytes("\0".join(argv).encode() + b"\0")
        (proc / pid / "task" / pid / "children").write_text(children)

    serve = ["/opt/venv/bin/python", "/opt/venv/bin/pepnet", "serve", "--host", "0.0.0.0"]
    process("1", *serve, "--http-port", "9001")
    assert check["http_port"](check["server_argv"](proc)) == "9001"
    monkeypatch.setenv("PEPNET_HTTP_PORT", "9002")
    assert check["http_port"](check["server_argv"](proc)) == "9001"  # flags win, as in the server
    (proc / "1" / "cmdline").write_bytes(b"\0".join(s.encode() for s in [*serve, "--http-port=9003"]))
    assert check["http_port"](check["server_argv"](proc)) == "9003"

    init = tmp_path / "init"
    proc = init
    process("1", "/sbin/tini", "--", children="7 ")
    process("7", *serve)
    assert check["http_port"](check["server_argv"](proc)) == "9002"  # no flag: the environment
    monkeypatch.delenv("PEPNET_HTTP_PORT")
    assert check["http_port"](check["server_argv"](proc)) == check["DEFAULT_HTTP_PORT"]
    assert check["server_argv"](tmp_path / "none") == []


def test_the_kserve_inference_service_serves_the_triton_repository(tmp_path):
    """docker/k8s/kserve/: Triton on the repository `pepnet export --triton-repo` writes, under the
    model name `pepnet serve` uses, so that clients' /v2/models/pepnet/... work against both."""
    from pepnet import BUNDLED_MODEL
    from pepnet.export.triton import write_triton_repo

    (doc,) = yaml.safe_load_all((DOCKER / "k8s" / "kserve" / "inferenceservice.yaml").read_text())
    assert (doc["apiVersion"], doc["kind"]) == ("serving.kserve.io/v1beta1", "InferenceService")
    model = doc["spec"]["predictor"]["model"]
    assert model["modelFormat"] == {"name": "triton"} and model["protocolVersion"] == "v2"
    assert model["runtime"] == "kserve-tritonserver" and model["storageUri"].endswith("/triton")
    assert [p["name"] for p in model["ports"]] == ["h2c"]  # gRPC
    requests, limits = model["resources"]["requests"], model["resources"]["limits"]
    assert float(requests["cpu"]) <= float(limits["cpu"])
    # the repository: <storageUri>/pepnet/config.pbtxt and <storageUri>/pepnet/1/model.onnx
    root = write_triton_repo(BUNDLED_MODEL, tmp_path / "triton")
    assert root.name == ServerSettings().model_name
    assert (root / "1" / "model.onnx").read_bytes() == BUNDLED_MODEL.read_bytes()
    config = (root / "config.pbtxt").read_text()
    assert f'name: "{root.name}"' in config and 'backend: "onnxruntime"' in config
    assert doc["metadata"]["labels"]["app.kubernetes.io/name"] == "pepnet"
