#!/usr/bin/env bash
# The Debian packages the tests need, installed with apt-get when any is missing (`make test` and
# .ci/run call this). Nothing to do when all are installed, so it needs root only to install.
# What it cannot install (Python 3.11, make, git, Node.js 20, Go 1.26) is listed in the README.
set -euo pipefail

packages=(
  # the C++ SDK (clients/cpp): CMake, Ninja, a compiler, gRPC and protobuf with their code
  # generators, GoogleTest and nlohmann-json for its tests
  cmake ninja-build g++ libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
  libgtest-dev nlohmann-json3-dev
  # the viewer page's test (tests/test_viewer.py, through selenium)
  chromium chromium-driver
  # the server image test (docker/test-image.sh): buildah builds and mounts, debootstrap makes the
  # stand-in base when the Python image cannot be pulled, util-linux has unshare and nsenter
  buildah debootstrap util-linux
  # the viewer page's browser test (tests/test_viewer.py): headless Chromium and its WebDriver
  chromium chromium-driver
)

say() { echo "system-deps: $*" >&2; }

if ! command -v dpkg-query > /dev/null || ! command -v apt-get > /dev/null; then
  say "not a Debian system (no dpkg-query or apt-get): install the equivalents of these packages"
  say "yourself: ${packages[*]}"
  exit 1
fi

missing=()
for pkg in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2> /dev/null | grep -q "ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0

if [ "$(id -u)" != 0 ]; then
  say "missing Debian packages: ${missing[*]}"
  say "installing them needs root: sudo apt-get install ${missing[*]}"
  exit 1
fi
say "installing ${missing[*]}"
apt-get update -qq -o DPkg::Lock::Timeout=300
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -o DPkg::Lock::Timeout=300 "${missing[@]}" > /dev/null
