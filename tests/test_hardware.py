"""CPU capability checks (dinovo_slam/hardware.py): bfloat16 autocast is chosen by `auto` only where the CPU
has it natively. Known answers: cpuinfo files written here, one per kind of CPU."""
from __future__ import annotations

from pathlib import Path

from dinovo_slam.hardware import cpu_flags, cpu_has_native_bf16, uses_bfloat16

XEON = "processor\t: 0\nmodel name\t: Intel Xeon\nflags\t\t: fpu sse avx2 avx512f avx512_bf16 amx_tile\n\n" \
       "processor\t: 1\nflags\t\t: fpu\n"
EPYC = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse avx avx2 fma\n"


def _cpuinfo(tmp_path: Path, text: str) -> str:
    p = tmp_path / "cpuinfo"
    p.write_text(text)
    cpu_flags.cache_clear()
    return str(p)


def test_native_bfloat16_is_read_from_the_first_processors_flags(tmp_path: Path) -> None:
    assert cpu_has_native_bf16(_cpuinfo(tmp_path, XEON))
    assert not cpu_has_native_bf16(_cpuinfo(tmp_path, EPYC))
    assert not cpu_has_native_bf16(str(tmp_path / "missing"))  # not Linux: no claim of native bfloat16
    cpu_flags.cache_clear()


def test_train_dtype_auto_means_bfloat16_on_cuda_and_explicit_choices_hold() -> None:
    assert uses_bfloat16("auto", "cuda:0")
    assert uses_bfloat16("bfloat16", "cpu") and not uses_bfloat16("float32", "cuda")
    assert uses_bfloat16("auto", "cpu") == cpu_has_native_bf16()
