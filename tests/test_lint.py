"""Static checks that tests cannot reach by running code: names used but never defined (a code path
no test executes, such as a benchmark worker, fails only when someone runs it) and dead imports."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_pyflakes_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed (it comes with the project's test extra)")
    r = subprocess.run([ruff, "check", "--no-cache", "--select", "F", "--output-format", "concise",
                        "cf2loc_jax", "tests", "bin", "configs"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
