"""Packaging: one distribution `pepnet`; the top-level folders are its sub-packages only (the wheel's
layout: tests/test_deploy.py, which builds it from the images' build context)."""

from __future__ import annotations

import subprocess
import sys


def test_no_bare_top_level_packages(tmp_path):
    """Outside the source tree, only `pepnet.*` is importable."""
    code = (
        "import importlib.util as u, pepnet.model.config; "
        "print([m for m in ('model', 'export', 'server') if u.find_spec(m) is not None])"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_cli_info_prints_counts():
    out = subprocess.run(
        [sys.executable, "-m", "pepnet", "info", "--variant", "pepnet-tiny", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert '"parameters": 64736' in out.stdout
