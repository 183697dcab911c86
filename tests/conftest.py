"""Shared test set-up: CPU only, a stable Warp kernel cache, few threads (CI has 2 cores)."""

import os
from pathlib import Path

os.environ.setdefault("CUDA_VISIBLE_DEVICES", "")
os.environ.setdefault("WARP_CACHE_PATH", str(Path.home() / ".cache" / "meshpriordit" / "warp"))

import torch  # noqa: E402

torch.set_num_threads(1)  # tiny test models: extra threads only add sync cost on 2 busy cores
