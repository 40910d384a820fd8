"""The code passes the lint configuration in ``ruff.toml`` (pycodestyle E/W and pyflakes F at
the package's line length of 100).

ruff is an external tool (in the ``test`` extra, so ``./dev.sh`` installs it); where it is not
installed (e.g. ``colcon test`` on a ROS machine) the test is skipped, saying so.
"""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ["aac_ros", "test", "launch", "setup.py"]


def test_ruff_check_is_clean():
    if importlib.util.find_spec("ruff") is None:
        pytest.skip("ruff is not installed (pip install 'ruff>=0.6', or the package's test extra)")
    # run from the repository root so ruff reads ruff.toml; no cache files in the tree
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache",
                        "--output-format", "concise", *PATHS],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        pytest.fail(f"ruff check (exit {r.returncode}):\n{r.stdout}{r.stderr}", pytrace=False)
