# The training image: `pepnet train`, `pepnet evaluate`, `pepnet export` (and `torchrun` for DDP).
#
#   docker build -f docker/train.Dockerfile -t pepnet-train:0.1.0-cpu .                       # CPU torch
#   docker build -f docker/train.Dockerfile --build-arg TORCH=cu132 -t pepnet-train:0.1.0-cu132 .
#   docker run --rm -v "$PWD/data:/work/data:ro" -v "$PWD/runs:/work/runs" pepnet-train:0.1.0-cpu \
#       train data/shapes_rotation --out runs/tiny --model pepnet-tiny
#   docker run --rm --gpus all --shm-size 2g ... pepnet-train:0.1.0-cu132 train ... --device cuda
#
# TORCH names the PyTorch variant (cpu, cu132, ...), TORCH_VERSION the release (pinned: the one the
# project is tested with; a variant must exist for it), and TORCH_INDEX_URL the wheel index torch
# comes from, by default PyTorch's for that variant. Behind a mirror, point TORCH_INDEX_URL at its
# copy of that index, or set it empty to take torch from pip's own index (PIP_INDEX_URL, also a
# build argument, which the rest of the install uses too). The build checks that the torch it got
# has CUDA exactly when TORCH is not cpu. The CUDA wheels bring the CUDA runtime as pip packages;
# the host needs only the NVIDIA driver and the NVIDIA Container Toolkit. See docs/DEPLOY.md.
#
# The dependencies are installed from pyproject.toml alone, in a layer before the sources: a code
# change rebuilds only the layers after it and does not download torch again. pip's cache is a
# build cache mount (BuildKit, buildah), so a changed pyproject.toml reuses the wheels it had.

ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore
ARG TORCH=cpu
ARG TORCH_VERSION=2.16.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/${TORCH}
# A mirror for everything pip installs (empty: pip's default); ARGs reach RUN as environment.
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
WORKDIR /src
COPY pyproject.toml ./
# torch first, from the index of the chosen variant; then the rest of `[train]`, which finds it.
RUN --mount=type=cache,target=/root/.cache/pip \
    python -m venv /opt/venv \
 && /opt/venv/bin/pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "torch==${TORCH_VERSION}" \
 && python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies'] + p['optional-dependencies']['train']))" > /tmp/requirements.txt \
 && /opt/venv/bin/pip install -r /tmp/requirements.txt \
 && /opt/venv/bin/python -c "import sys, torch; cuda = torch.version.cuda; \
print('torch', torch.__version__, 'cuda', cuda); sys.exit((cuda is None) != ('${TORCH}' == 'cpu'))"
COPY README.md ./
COPY pepnet/ pepnet/
COPY model/ model/
COPY export/ export/
COPY server/ server/
# The project itself; `[train]` is already satisfied, so nothing is downloaded here.
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels . \
 && /opt/venv/bin/pip install --no-cache-dir "$(ls /wheels/pepnet-*.whl)[train]"

FROM ${PYTHON_IMAGE} AS runtime
RUN groupadd --system --gid 10001 pepnet \
 && useradd --system --uid 10001 --gid pepnet --create-home --shell /usr/sbin/nologin pepnet
COPY --from=build /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH PYTHONUNBUFFERED=1
# Mount the data and a folder for the runs here; the paths given to pepnet are relative to it.
WORKDIR /work
USER 10001:10001
ENTRYPOINT ["pepnet"]
CMD ["--help"]
