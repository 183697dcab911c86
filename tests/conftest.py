"""Shared test set-up: CPU only, a stable Warp kernel cache, few threads (CI has 2 cores)."""

import importlib.util
import os
from pathlib import Path

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("WARP_CACHE_PATH", str(Path.home() / ".cache" / "meshpriordit" / "warp"))

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)  # tiny test models: extra threads only add sync cost on 2 busy cores


@pytest.fixture
def bench_script():
    """Load a script of bench/ by name as a module (bench/ is scripts, not a package); running it puts the
    repository root on sys.path, so the `bench` helpers it imports become importable too."""
    root = Path(__file__).resolve().parents[1]

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"bench_{name}", root / "bench" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
