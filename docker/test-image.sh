#!/usr/bin/env bash
# Build the server image (docker/server.Dockerfile) with buildah and probe it from outside, as CI does
# (.ci/run). Needs root, buildah, debootstrap, util-linux (unshare, nsenter) and the project's venv.
#
#   bash docker/test-image.sh          # IMAGE_MAX_MB=265, IMAGE_TAG=localhost/pepnet-server:ci
#
# 1. The base: the Dockerfile's PYTHON_IMAGE from local storage, else pulled, else (no registry for
#    it, as on the CI machines) a stand-in under a name of its own (STANDIN, never the official
#    name, so that no other build takes it for the Python image): Debian bookworm by debootstrap
#    with Debian's python3 (3.11), `/usr/local/bin/python` and `pip` linked to it.
# 2. The build: buildah bud --format docker (the OCI format would drop HEALTHCHECK), chroot
#    isolation, host network, and the CA bundle that pip is configured with (`pip config list`)
#    mounted over the image's own in the RUN steps: HTTPS may be intercepted by a proxy. No layer
#    cache; the image the tag named before is removed, nothing else in buildah's storage.
# 3. The run: docker/probe_image.py enters the mounted image read-only as its user and checks
#    readiness, real windows over every door, the HEALTHCHECK, no torch, size, SIGTERM drain, logs.
set -euo pipefail
cd "$(dirname "$0")/.."

TAG=${IMAGE_TAG:-localhost/pepnet-server:ci}
STANDIN=${STANDIN_IMAGE:-localhost/pepnet-standin-python:3.11-bookworm}
MAX_MB=${IMAGE_MAX_MB:-265}
PY=${PYTHON:-.venv/bin/python}
SUITE=bookworm
t0=$SECONDS
say() { echo "test-image: $* ($((SECONDS - t0)) s)"; }

for tool in buildah debootstrap unshare nsenter chroot; do
  command -v "$tool" > /dev/null || { echo "test-image: $tool is missing (apt-get install buildah debootstrap)" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "test-image: needs root (buildah mount, unshare, chroot)" >&2; exit 2; }

official=$(sed -n 's/^ARG PYTHON_IMAGE=//p' docker/server.Dockerfile)  # buildah: docker.io/library/...
work=$(mktemp -d /var/tmp/pepnet-image.XXXXXX)  # on disk: the stand-in's root file system is large
ctr=
cleanup() {
  if [ -n "${ctr:-}" ]; then
    buildah umount "$ctr" > /dev/null 2>&1 || true
    buildah rm "$ctr" > /dev/null 2>&1 || true
  fi
  rm -rf "$work"
}
trap cleanup EXIT
# The official image sets PYTHON_VERSION; a stand-in an older run of this script left under the
# official name does not, and is not taken for it.
is_official() {
  buildah inspect --type image --format '{{range .OCIv1.Config.Env}}{{println .}}{{end}}' "$1" 2> /dev/null \
    | grep -q '^PYTHON_VERSION='
}

# The CA bundle pip uses (global.cert or site.cert); the system's when none is configured.
cert=$("$PY" -m pip config list 2> /dev/null | sed -n "s/^[a-z:]*\.cert='\(.*\)'$/\1/p" | head -n 1)
cert=${cert:-/etc/ssl/certs/ca-certificates.crt}

standin() {  # a stand-in for the python slim image, under its own name
  local rootfs mirror box mnt
  rootfs=$work/standin
  mirror=$(sed -n 's/^URIs: *\([^ ]*\).*/\1/p' /etc/apt/sources.list.d/debian.sources 2> /dev/null | head -n 1)
  mirror=${mirror:-http://deb.debian.org/debian}
  say "$official cannot be pulled: making the stand-in $STANDIN with debootstrap ($SUITE, $mirror)"
  nice -n 5 debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
    "$SUITE" "$rootfs" "$mirror" > "$work/debootstrap.log" 2>&1 \
    || { tail -n 20 "$work/debootstrap.log" >&2; exit 1; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/* "$rootfs"/usr/share/info/*
  ln -sf /usr/bin/python3 "$rootfs/usr/local/bin/python"
  ln -sf /usr/bin/pip3 "$rootfs/usr/local/bin/pip"
  box=$(buildah from scratch)
  mnt=$(buildah mount "$box")
  cp -a "$rootfs"/. "$mnt"/
  buildah umount "$box" > /dev/null
  buildah config --env PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin \
    --env LANG=C.UTF-8 --cmd '["python3"]' "$box"
  buildah commit --quiet --rm "$box" "$STANDIN" > /dev/null
  rm -rf "$rootfs"
}

if is_official "$official"; then
  base=$official
  say "base $base: in local storage"
elif timeout 120 buildah pull --quiet "$official" > /dev/null 2>&1 && is_official "$official"; then
  base=$official
  say "base $base: pulled"
elif buildah inspect --type image "$STANDIN" > /dev/null 2>&1; then
  base=$STANDIN
  say "base: $official cannot be pulled; the stand-in $base from local storage"
else
  standin
  base=$STANDIN
  say "base: $official cannot be pulled; the stand-in $base made"
fi

say "building docker/server.Dockerfile as $TAG on $base (CA bundle $cert)"
build_start=$SECONDS
before=$(buildah images --quiet --no-trunc "$TAG" 2> /dev/null || true)
nice -n 5 buildah bud --isolation chroot --network host --format docker \
  --build-arg PYTHON_IMAGE="$base" -v "$cert:/etc/ssl/certs/ca-certificates.crt:ro" \
  -f docker/server.Dockerfile -t "$TAG" . > "$work/build.log" 2>&1 \
  || { tail -n 40 "$work/build.log" >&2; echo "test-image: build failed" >&2; exit 1; }
grep '^slim_venv: ' "$work/build.log" || true
# the image this tag named before, now untagged (only that one: the rest of the storage is not ours)
if [ -n "$before" ] && [ "$before" != "$(buildah images --quiet --no-trunc "$TAG")" ]; then
  buildah rmi "$before" > /dev/null 2>&1 || true
fi
say "built in $((SECONDS - build_start)) s, $(buildah images --format '{{.Size}}' "$TAG")"

ctr=$(buildah from --pull=false "$TAG")
mnt=$(buildah mount "$ctr")
buildah inspect --type image "$TAG" > "$work/config.json"
say "probing the image (root file system $mnt)"
"$PY" docker/probe_image.py --rootfs "$mnt" --config "$work/config.json" --max-mb "$MAX_MB"
say "image test passed"
