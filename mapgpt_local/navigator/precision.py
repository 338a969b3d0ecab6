"""Which precision a training run uses on this CPU.

bfloat16 autocast is faster than float32 only where the CPU does bfloat16 arithmetic
itself (x86 ``avx512_bf16`` or ``amx_bf16``, Arm ``bf16``); elsewhere PyTorch emulates
it, and one 1024x640x2048 matmul took 8.9 s against float32's 0.055 s on a two-core
AMD EPYC without AVX-512 (``torch.autocast("cpu", dtype=torch.bfloat16)``, one
thread). ``--precision auto`` picks from the CPU's flags; a resumed run keeps the
precision it recorded, since its settings must match."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

PRECISIONS = ("float32", "bfloat16")
NATIVE_BFLOAT16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The instruction-set flags the kernel reports (x86 ``flags``, Arm
    ``Features``); empty where there is no such file (macOS, Windows)."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return frozenset()
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            flags.update(value.split())
    return frozenset(flags)


def native_bfloat16(flags: Iterable[str]) -> bool:
    return bool(NATIVE_BFLOAT16_FLAGS & set(flags))


def choose_precision(requested: str, flags: Iterable[str], recorded: str | None = None) -> tuple[str, str | None]:
    """``(precision, warning or None)`` for ``--precision requested`` on a CPU with
    ``flags``; ``recorded``: the precision of the run being resumed, if any."""
    if requested not in (*PRECISIONS, "auto"):
        raise ValueError(f"precision {requested!r} is not one of auto, {', '.join(PRECISIONS)}")
    native = native_bfloat16(flags)
    if requested == "auto":
        chosen = recorded if recorded in PRECISIONS else ("bfloat16" if native else "float32")
    else:
        chosen = requested
    if chosen == "bfloat16" and not native:
        why = "the run being resumed recorded it" if requested == "auto" else "--precision bfloat16"
        return chosen, (f"bfloat16 ({why}) on a CPU without native bfloat16 (none of "
                        f"{', '.join(sorted(NATIVE_BFLOAT16_FLAGS))} in its flags): PyTorch emulates it, "
                        "about a hundred times slower than float32")
    return chosen, None
