"""The lent-GPU scripts are loaded by name as modules (tools/lent-gpu/ is scripts, not a package)."""

import importlib.util
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parents[1]


@pytest.fixture
def lent_gpu_script():
    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"lent_gpu_{name}", HERE / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
