#!/usr/bin/env bash
# Build the server image (docker/server.Dockerfile) with buildah and probe it from outside, as CI does
# (.ci/run). Needs root, buildah, debootstrap, util-linux (unshare, nsenter) and the project's venv.
#
#   bash docker/test-image.sh          # IMAGE_MAX_MB=250, IMAGE_TAG=localhost/pepnet-server:ci
#
# 1. The base: the Dockerfile's PYTHON_IMAGE from local storage, else pulled, else (no registry for
#    it, as on the CI machines) a stand-in of the same name: Debian bookworm by debootstrap with
#    Debian's python3 (3.11), `/usr/local/bin/python` and `pip` linked to it.
# 2. The build: buildah bud --format docker (the OCI format would drop HEALTHCHECK), chroot
#    isolation, host network, and the CA bundle that pip is configured with (`pip config list`)
#    mounted over the image's own in the RUN steps: HTTPS may be intercepted by a proxy.
# 3. The run: docker/probe_image.py enters the mounted image read-only as its user and checks
#    readiness, real windows over every door, the HEALTHCHECK, no torch, size, SIGTERM drain, logs.
set -euo pipefail
cd "$(dirname "$0")/.."

TAG=${IMAGE_TAG:-localhost/pepnet-server:ci}
MAX_MB=${IMAGE_MAX_MB:-250}
PY=${PYTHON:-.venv/bin/python}
SUITE=bookworm
t0=$SECONDS
say() { echo "test-image: $* ($((SECONDS - t0)) s)"; }

for tool in buildah debootstrap unshare nsenter chroot; do
  command -v "$tool" > /dev/null || { echo "test-image: $tool is missing (apt-get install buildah debootstrap)" >&2; exit 2; }
done
[ "$(id -u)" = 0 ] || { echo "test-image: needs root (buildah mount, unshare, chroot)" >&2; exit 2; }

base=$(sed -n 's/^ARG PYTHON_IMAGE=//p' docker/server.Dockerfile)
full=$base  # buildah qualifies a short name as Docker Hub's (docker.io/library/...)

# The CA bundle pip uses (global.cert or site.cert); the system's when none is configured.
cert=$("$PY" -m pip config list 2> /dev/null | sed -n "s/^[a-z:]*\.cert='\(.*\)'$/\1/p" | head -n 1)
cert=${cert:-/etc/ssl/certs/ca-certificates.crt}

standin() {  # a stand-in for the python slim image, tagged with its name
  local rootfs mirror ctr mnt
  rootfs=$(mktemp -d /var/tmp/pepnet-standin.XXXXXX)
  mirror=$(sed -n 's/^URIs: *\([^ ]*\).*/\1/p' /etc/apt/sources.list.d/debian.sources 2> /dev/null | head -n 1)
  mirror=${mirror:-http://deb.debian.org/debian}
  say "$full cannot be pulled: making a stand-in with debootstrap ($SUITE, $mirror)"
  nice -n 5 debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
    "$SUITE" "$rootfs" "$mirror" > "$rootfs.log" 2>&1 || { tail -n 20 "$rootfs.log" >&2; exit 1; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/* "$rootfs"/usr/share/info/*
  ln -sf /usr/bin/python3 "$rootfs/usr/local/bin/python"
  ln -sf /usr/bin/pip3 "$rootfs/usr/local/bin/pip"
  ctr=$(buildah from scratch)
  mnt=$(buildah mount "$ctr")
  cp -a "$rootfs"/. "$mnt"/
  buildah umount "$ctr" > /dev/null
  buildah config --env PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin \
    --env LANG=C.UTF-8 --cmd '["python3"]' "$ctr"
  buildah commit --quiet --rm "$ctr" "$full" > /dev/null
  rm -rf "$rootfs" "$rootfs.log"
}

if buildah inspect --type image "$full" > /dev/null 2>&1; then
  say "base $full: in local storage"
elif timeout 120 buildah pull --quiet "$full" > /dev/null 2>&1; then
  say "base $full: pulled"
else
  standin
  say "base $full: stand-in made"
fi

say "building docker/server.Dockerfile as $TAG (CA bundle $cert)"
build_start=$SECONDS
nice -n 5 buildah bud --isolation chroot --network host --format docker --layers \
  -v "$cert:/etc/ssl/certs/ca-certificates.crt:ro" \
  -f docker/server.Dockerfile -t "$TAG" . > /tmp/pepnet-image-build.log 2>&1 \
  || { tail -n 40 /tmp/pepnet-image-build.log >&2; echo "test-image: build failed" >&2; exit 1; }
grep '^slim_venv: ' /tmp/pepnet-image-build.log || true
say "built in $((SECONDS - build_start)) s, $(buildah images --format '{{.Size}}' "$TAG")"

work=$(mktemp -d)
ctr=$(buildah from --pull=false "$TAG")
cleanup() {
  buildah umount "$ctr" > /dev/null 2>&1 || true
  buildah rm "$ctr" > /dev/null 2>&1 || true
  rm -rf "$work"
  # earlier builds' untagged layers (the tagged base and image stay), so runs do not fill the disk
  buildah rmi --prune > /dev/null 2>&1 || true
}
trap cleanup EXIT
mnt=$(buildah mount "$ctr")
buildah inspect --type image "$TAG" > "$work/config.json"
say "probing the image (root file system $mnt)"
"$PY" docker/probe_image.py --rootfs "$mnt" --config "$work/config.json" --max-mb "$MAX_MB"
say "image test passed"
