"""What the CPU can do natively, for choices that depend on it (bfloat16 autocast)."""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

# CPU flags (Linux /proc/cpuinfo) of native bfloat16 arithmetic: without one, torch emulates bfloat16 on
# the CPU. Measured here: the reduced training network took 1.1 s a step in bfloat16 on an Intel Xeon with
# AVX512-BF16, but 20 s on an AMD EPYC with AVX2 only, where float32 took 2.4 s.
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


@lru_cache(maxsize=None)
def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> frozenset[str]:
    """The first processor's flags; empty where the file is missing (not Linux) or unreadable."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def cpu_has_native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether bfloat16 runs natively on this CPU (AVX512-BF16 or AMX-BF16)."""
    return any(f in cpu_flags(cpuinfo) for f in NATIVE_BF16_FLAGS)


def uses_bfloat16(dtype: str, device: str) -> bool:
    """Whether a `dtype` setting (`train.dtype`, `frontend.learned.dtype`) means bfloat16 autocast on
    `device`: auto picks it on CUDA and on a CPU with native bfloat16, where it is faster; elsewhere the CPU
    emulates it (8x slower)."""
    if dtype != "auto":
        return dtype == "bfloat16"
    return str(device).startswith("cuda") or cpu_has_native_bf16()
