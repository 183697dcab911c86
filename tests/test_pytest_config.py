"""The suite runs under the `pytest` command too, not only `python -m pytest` (which puts the working directory on
sys.path): test folders without __init__.py (tests/clothsim, ...) must not shadow the packages they test."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_pytest_command_imports_the_packages_not_the_test_folders():
    # -I: no working directory on sys.path, as for the `pytest` console script; the repository root then comes
    # only from pyproject's pythonpath. test_bench.py imports `from clothsim import SimConfig` at collection, which
    # fails where tests/clothsim is taken for a namespace package `clothsim`.
    code = ("import sys, pytest; sys.exit(pytest.main(['tests/clothsim/test_bench.py', '-q', '-p', 'no:randomly', "
            "'-p', 'no:cacheprovider']))")
    # -B: no bytecode (-I ignores PYTHONDONTWRITEBYTECODE), so the suite leaves no __pycache__ in the tree
    result = subprocess.run([sys.executable, "-I", "-B", "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert " passed" in result.stdout
