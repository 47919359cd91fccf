"""Remove from the server image's venv what the server never imports (the image build runs it):
the packages' own test suites, onnxruntime's offline tools (quantization, transformers, tools) and
its C-API library (the Python module links onnxruntime statically), numpy's build tools and C
headers. Prints what each removal saved.

    python docker/slim_venv.py /opt/venv
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

REMOVE = (
    "onnxruntime/quantization",
    "onnxruntime/transformers",
    "onnxruntime/tools",
    "onnxruntime/capi/libonnxruntime.so*",
    "numpy/f2py",  # building Fortran extensions
    "numpy/distutils",
    "numpy/_core/include",  # C headers for building extensions
    "numpy/_pyinstaller",
    "numpy/random/_examples",
)


def size(path: Path) -> int:
    if path.is_file() or path.is_symlink():
        return path.lstat().st_size
    return sum(f.lstat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())


def remove(path: Path) -> int:
    freed = size(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()
    return freed


def main(venv: Path) -> None:
    (site,) = venv.glob("lib/python3*/site-packages")
    freed: dict[str, int] = {}
    for pattern in REMOVE:
        for path in site.glob(pattern):
            freed[str(path.relative_to(site))] = remove(path)
    for path in sorted(p for p in site.glob("*/**/tests") if p.is_dir()):  # `**`: also */tests
        if path.exists():
            top = path.relative_to(site).parts[0]
            freed[f"{top}/**/tests"] = freed.get(f"{top}/**/tests", 0) + remove(path)
    for name, n in sorted(freed.items(), key=lambda kv: -kv[1]):
        print(f"slim_venv: removed {name}: {n / 1e6:.1f} MB")
    print(f"slim_venv: {sum(freed.values()) / 1e6:.1f} MB removed from {site}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
