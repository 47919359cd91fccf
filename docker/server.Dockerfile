# The pose server image: `pepnet serve` (REST :8000, gRPC :50051) on onnxruntime, no torch.
#
#   docker build -f docker/server.Dockerfile -t pepnet-server:0.1.0 .     # from the repository root
#   buildah bud --format docker -f docker/server.Dockerfile -t pepnet-server:0.1.0 .  # keeps HEALTHCHECK
#   docker run --rm -p 8000:8000 -p 50051:50051 -e PEPNET_MAX_BATCH=16 pepnet-server:0.1.0
#
# Settings are `PEPNET_*` environment variables (docs/SERVER.md); flags after the image name are
# appended to `pepnet serve`. docker/test-image.sh builds and probes it. See docs/DEPLOY.md.

# Pinned by tag; pin the digest too (python:3.11.14-slim-bookworm@sha256:...) for bit-for-bit rebuilds.
ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

# --- build: the project's wheel, installed with the `serve` extra only into /opt/venv ---
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
WORKDIR /src
COPY pyproject.toml README.md ./
COPY pepnet/ pepnet/
COPY model/ model/
COPY export/ export/
COPY server/ server/
RUN pip wheel --no-deps --wheel-dir /wheels .
# Only `[serve]`: onnxruntime, the two doors, pydantic. Never `[train]` (torch and its CUDA wheels).
# The venv has no pip or setuptools: the base image's pip installs into it (--python). Then what
# the server never imports goes: test suites, type stubs, onnxruntime's offline tools.
COPY docker/slim_venv.py /opt/pepnet/slim_venv.py
RUN python -m venv --without-pip /opt/venv \
 && pip --python /opt/venv/bin/python install "$(ls /wheels/pepnet-*.whl)[serve]" \
 && /opt/venv/bin/python /opt/pepnet/slim_venv.py /opt/venv
# Fails the build when torch, onnx, pip or any nvidia-* package got in, or the bundled model is missing.
COPY docker/check_image.py /opt/pepnet/check_image.py
RUN /opt/venv/bin/python /opt/pepnet/check_image.py --image \
 && /opt/venv/bin/pepnet serve --help > /dev/null

# --- base: the Python image less what a server never runs, flattened into the runtime stage ---
# The user, then out: installers (pip, setuptools, wheel, ensurepip and its wheels), the package
# manager and perl (apt, dpkg and its data, gnutls that only apt uses), iconv modules (Python has
# its own codecs), stdlib parts for development only, documentation. Extend this image by building
# your own from this file (it has no package manager), or COPY files in.
FROM ${PYTHON_IMAGE} AS base
RUN groupadd --system --gid 10001 pepnet \
 && useradd --system --uid 10001 --gid pepnet --no-create-home --home-dir /tmp --shell /usr/sbin/nologin pepnet \
 && for lib in /usr/local/lib/python3*/site-packages /usr/lib/python3/dist-packages; do \
      rm -rf "$lib"/pip "$lib"/pip-* "$lib"/setuptools "$lib"/setuptools-* "$lib"/wheel "$lib"/wheel-* \
             "$lib"/pkg_resources "$lib"/_distutils_hack "$lib"/distutils-precedence.pth; \
    done \
 && rm -rf /usr/local/bin/pip* /usr/local/bin/wheel /usr/bin/pip* /usr/share/python-wheels \
    /usr/local/lib/python3*/ensurepip /usr/lib/python3.*/ensurepip \
    /usr/local/lib/python3*/lib2to3 /usr/lib/python3.*/lib2to3 /usr/local/lib/python3*/pydoc_data \
    /usr/lib/python3.*/pydoc_data /usr/local/lib/python3*/idlelib /usr/local/lib/python3*/tkinter \
    /usr/local/lib/python3*/turtledemo /usr/local/lib/python3*/test /usr/lib/python3.*/test \
    /usr/bin/apt* /usr/lib/apt /usr/lib/x86_64-linux-gnu/libapt-* /usr/lib/*-linux-gnu/libgnutls* \
    /usr/lib/*-linux-gnu/libunistring* /usr/lib/*-linux-gnu/libp11-kit* /usr/lib/*-linux-gnu/libhogweed* \
    /usr/lib/*-linux-gnu/libnettle* /usr/lib/*-linux-gnu/libtasn1* /etc/apt /var/lib/apt /var/cache/apt \
    /usr/bin/dpkg* /var/lib/dpkg /etc/dpkg /usr/bin/perl* /usr/lib/*-linux-gnu/perl-base /usr/share/perl5 \
    /usr/lib/*-linux-gnu/gconv /usr/share/doc /usr/share/man /usr/share/info /usr/share/locale \
    /var/cache/debconf /var/log/*

# --- runtime: the trimmed base in one layer, the venv, the health check, a non-root user ---
FROM scratch AS runtime
# The whole trimmed file system on purpose: that is what makes the removals above count.
# hadolint ignore=DL3067
COPY --from=base / /
COPY --from=build /opt/venv /opt/venv
COPY docker/healthcheck.py /opt/pepnet/healthcheck.py
# The bytecode was compiled at install time: the root file system can be read-only. HOME and the
# cache are on /tmp (a tmpfs in compose.yaml and k8s/), so nothing warns about a missing home.
# PATH and LANG as the Python image sets them (a scratch stage inherits no ENV).
ENV PATH=/opt/venv/bin:/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 HOME=/tmp XDG_CACHE_HOME=/tmp/.cache
WORKDIR /opt/pepnet
USER 10001:10001
EXPOSE 8000 50051
# The health check finds the REST port however it was set (--http-port, PEPNET_HTTP_PORT, default).
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
  CMD ["python", "/opt/pepnet/healthcheck.py"]
# SIGTERM starts the drain (readiness false, in-flight work finishes within PEPNET_GRACE_PERIOD_S).
STOPSIGNAL SIGTERM
ENTRYPOINT ["pepnet", "serve", "--host", "0.0.0.0"]
