# The training image: `pepnet train`, `pepnet evaluate`, `pepnet export` (and `torchrun` for DDP).
#
#   docker build -f docker/train.Dockerfile -t pepnet-train:0.1.0-cpu .                       # CPU torch
#   docker build -f docker/train.Dockerfile --build-arg TORCH=cu126 -t pepnet-train:0.1.0-cu126 .
#   docker run --rm -v "$PWD/data:/work/data:ro" -v "$PWD/runs:/work/runs" pepnet-train:0.1.0-cpu \
#       train data/shapes_rotation --out runs/tiny --model pepnet-tiny
#   docker run --rm --gpus all --shm-size 2g ... pepnet-train:0.1.0-cu126 train ... --device cuda
#
# TORCH names the PyTorch variant (cpu, cu126, cu128, ...) and TORCH_INDEX_URL the wheel index torch
# comes from, by default PyTorch's for that variant. Behind a mirror, point TORCH_INDEX_URL at its
# copy of that index, or set it empty to take torch from pip's own index (PIP_INDEX_URL, also a
# build argument, which the rest of the install uses too). The build checks that the torch it got
# has CUDA exactly when TORCH is not cpu. The CUDA wheels bring the CUDA runtime as pip packages;
# the host needs only the NVIDIA driver and the NVIDIA Container Toolkit. See docs/DEPLOY.md.

ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY pepnet/ pepnet/
COPY model/ model/
COPY export/ export/
COPY server/ server/
RUN pip wheel --no-deps --wheel-dir /wheels .
ARG TORCH=cpu
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/${TORCH}
# A mirror for everything pip installs (empty: pip's default); ARGs reach RUN as environment.
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
# torch first, from the index of the chosen variant; `[train]` then finds it installed.
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch \
 && /opt/venv/bin/pip install "$(ls /wheels/pepnet-*.whl)[train]" \
 && /opt/venv/bin/python -c "import sys, torch; cuda = torch.version.cuda; \
print('torch', torch.__version__, 'cuda', cuda); sys.exit((cuda is None) != ('${TORCH}' == 'cpu'))"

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
