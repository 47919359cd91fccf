#!/usr/bin/env bash
# Validate the deployment files with the real validators (CI: .ci/run; about 2 minutes the first
# time, for the Go build):
#   - kustomize build of docker/k8s (kustomize's own library, krusty), every manifest it renders
#     then against the Kubernetes schemas in strict mode (kubernetes-validate, offline): a
#     misspelt or misplaced field fails;
#   - docker/compose.yaml through compose-go, the loader and schema of `docker compose config`;
#   - hadolint on both Dockerfiles, warnings included.
# Each validator is also shown a broken file, which it must refuse.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
BIN=${VALIDATE_BIN:-${TMPDIR:-/tmp}/pepnet-validate}
out=$(mktemp -d)
trap 'rm -rf "$out" docker/.compose-broken.yaml' EXIT
t0=$SECONDS

command -v go > /dev/null || PATH=$PATH:/usr/local/go/bin  # where the Go toolchain lives on these machines
(cd docker/validate && GOFLAGS=-mod=readonly nice -n 5 go build -o "$BIN" .)
echo "validate: built docker/validate ($((SECONDS - t0)) s)"

"$BIN" kustomize docker/k8s > "$out/k8s.yaml"
grep -q 'image: pepnet-server:0.1.0' "$out/k8s.yaml"
"$PY" -m kubernetes_validate --strict --quiet "$out/k8s.yaml"
echo "validate: kustomize build docker/k8s: $(grep -c '^kind:' "$out/k8s.yaml") manifests, strict schemas ok"
sed 's/^\(\s*\)containerPort:/\1containerPorts:/' docker/k8s/deployment.yaml > "$out/broken.yaml"
if "$PY" -m kubernetes_validate --strict --quiet "$out/broken.yaml" > /dev/null 2>&1; then
  echo "validate: a misspelt field passed the schema check" >&2; exit 1
fi

"$BIN" compose docker/compose.yaml > "$out/compose.yaml"
grep -q 'host_ip: 127.0.0.1' "$out/compose.yaml"
echo "validate: compose config docker/compose.yaml ok (ports on 127.0.0.1 by default)"
sed "s/restart: unless-stopped/restarts: unless-stopped/" docker/compose.yaml > docker/.compose-broken.yaml
if "$BIN" compose docker/.compose-broken.yaml > /dev/null 2>&1; then
  echo "validate: compose accepted a misspelt key (restarts)" >&2; exit 1
fi

"$(dirname "$PY")/hadolint" docker/server.Dockerfile docker/train.Dockerfile
echo "validate: hadolint ok; all deployment files valid ($((SECONDS - t0)) s)"
