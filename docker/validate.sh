#!/usr/bin/env bash
# Validate the deployment files with the real validators (tests/test_deploy.py runs it on docker/ and
# on broken copies, each of which it must refuse):
#
#   bash docker/validate.sh [DIR]    # DIR: docker/ (default) or a copy of its k8s/, compose.yaml, Dockerfiles
#
#   - kustomize build of DIR/k8s (kustomize's own library, krusty), then docker/check_k8s.py on every
#     manifest it renders: the Kubernetes schemas in strict mode (kubernetes-validate, offline) and
#     what they cannot see (selectors, named ports, the autoscaler's target, ConfigMap names,
#     quantities, the image's user, a manifest left out of the kustomization);
#   - DIR/compose.yaml through compose-go, the loader and schema of `docker compose config`;
#   - hadolint on both Dockerfiles, warnings included.
# Needs Go (docker/validate/go.mod names the version): the program is built when its sources are
# newer than the binary, about 2 minutes the first time (modules from the Go proxy), then cached.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
dir=$(cd "${1:-$repo/docker}" && pwd)
cd "$repo"
PY=${PYTHON:-.venv/bin/python}
BIN=${VALIDATE_BIN:-build/validate/pepnet-validate}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
t0=$SECONDS
fail() { echo "validate: $*" >&2; exit 1; }

if [ ! -x "$BIN" ] || [ -n "$(find docker/validate -newer "$BIN" -print -quit)" ]; then
  command -v go > /dev/null || PATH=$PATH:/usr/local/go/bin  # where the Go toolchain lives on these machines
  command -v go > /dev/null || fail "Go is missing: install the version docker/validate/go.mod names (README)"
  mkdir -p "$(dirname "$BIN")"
  (cd docker/validate && GOFLAGS=-mod=readonly nice -n 5 go build -o "$repo/$BIN" .)
  echo "validate: built docker/validate ($((SECONDS - t0)) s)"
fi

"$BIN" kustomize "$dir/k8s" > "$out/k8s.yaml"
grep -q 'image: pepnet-server:0.1.0' "$out/k8s.yaml" || fail "kustomize build: the image is not pepnet-server:0.1.0"
"$PY" docker/check_k8s.py "$out/k8s.yaml" "$dir"
echo "validate: kustomize build: $(grep -c '^kind:' "$out/k8s.yaml") manifests; strict schemas and references ok"

"$BIN" compose "$dir/compose.yaml" > "$out/compose.yaml"
grep -q 'host_ip: 127.0.0.1' "$out/compose.yaml" || fail "compose: the ports are not published on 127.0.0.1 by default"
echo "validate: compose config ok (ports on 127.0.0.1 by default)"

"$(dirname "$PY")/hadolint" "$dir/server.Dockerfile" "$dir/train.Dockerfile"
echo "validate: hadolint ok; all deployment files valid ($((SECONDS - t0)) s)"
