"""Check the environment of the server image: the serving stack is there, torch and CUDA are not,
and the bundled model is inside. The image build runs it (a failure stops the build), and
tests/test_deploy.py runs it in a fresh venv that holds only `pepnet[serve]`.

    python docker/check_image.py [--image]     # --image: also no pip, setuptools, wheel or onnx

Exit 0, or 1 with one line per broken rule.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import re
import sys

FORBIDDEN = {"torch", "torchvision", "torchaudio", "triton", "onnxruntime-gpu"}  # and every nvidia-*
# --image: the image's venv also holds no installers and no `onnx` (the server reads model metadata
# without it), so they cannot be used inside the running container either
NOT_IN_IMAGE = {"pip", "setuptools", "wheel", "onnx"}
SERVING = ("onnxruntime", "grpc", "fastapi", "uvicorn", "pepnet.server.runner")


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def problems(image: bool = False) -> list[str]:
    found = []
    installed = {canonical(d.metadata["Name"]) for d in importlib.metadata.distributions()}
    for name in sorted(installed):
        if name in FORBIDDEN or name.startswith("nvidia-"):
            found.append(f"{name}: installed, but the server image holds no torch or CUDA packages")
        if image and name in NOT_IN_IMAGE:
            found.append(f"{name}: installed, but the server image's venv holds no {sorted(NOT_IN_IMAGE)}")
    for module in SERVING:
        try:
            importlib.import_module(module)
        except ImportError as err:
            found.append(f"{module}: cannot be imported ({err})")
    if "torch" in sys.modules:
        found.append("torch: imported by the serving path")
    from pepnet import BUNDLED_MODEL

    if not BUNDLED_MODEL.is_file():
        found.append(f"{BUNDLED_MODEL}: the bundled model is missing")
    return found


if __name__ == "__main__":
    broken = problems(image="--image" in sys.argv[1:])
    print("\n".join(broken) or "server image: ok (serving stack, no torch or CUDA, bundled model)")
    sys.exit(1 if broken else 0)
