"""Which fused attention kernel scaled_dot_product_attention may use, for timing one against another.

On an H100, torch 2.11 prefers cuDNN attention; with ~133 tokens per window its 64 / 128 tiles waste up to half of
the work, so the benchmarks can pin FlashAttention-2 or the memory-efficient kernel instead (`--sdpa`). Enter the
context before anything is compiled: torch.compile picks the kernel when it traces.
"""

from __future__ import annotations

import contextlib

from torch.nn.attention import SDPBackend, sdpa_kernel

SDPA_BACKENDS = {
    "auto": None,
    "cudnn": SDPBackend.CUDNN_ATTENTION,
    "flash": SDPBackend.FLASH_ATTENTION,
    "efficient": SDPBackend.EFFICIENT_ATTENTION,
    "math": SDPBackend.MATH,
}


def sdpa_backend(name: str) -> contextlib.AbstractContextManager:
    """Restrict SDPA to one backend ("auto": torch's own choice)."""
    if name not in SDPA_BACKENDS:
        raise ValueError(f"unknown SDPA backend {name!r}; expected one of {sorted(SDPA_BACKENDS)}")
    backend = SDPA_BACKENDS[name]
    return contextlib.nullcontext() if backend is None else sdpa_kernel([backend])
