"""What the CPU is and what it computes natively, read from /proc/cpuinfo (Linux; elsewhere nothing is known).

Runs and checkpoints record the CPU's kind (machine, model, vector width) because results repeat bit for
bit only on one kind of CPU. Training asks
whether bf16 is native: with AVX512-BF16 or AMX a bf16 autocast step is 2-3x faster than float32, without
them oneDNN emulates bf16 and the same step is about 10x slower (docs/learned_policies.md, "Precision").
"""
from __future__ import annotations

import platform
from functools import lru_cache
from pathlib import Path

#: CPU flags that make bf16 matrix products native (x86: AVX512-BF16, AMX; Arm: the BF16 extension).
NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


@lru_cache(maxsize=1)
def _cpuinfo_first_processor() -> dict[str, str]:
    """The `key: value` lines of the first processor in /proc/cpuinfo; empty where there is none."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in text.splitlines():
        if not line.strip():
            if fields:
                break
            continue
        key, _, value = line.partition(":")
        fields.setdefault(key.strip().lower(), value.strip())
    return fields


def cpu_model() -> str:
    """The CPU's model name ("AMD EPYC", "Intel(R) Xeon(R) ..."); empty when unknown."""
    return _cpuinfo_first_processor().get("model name", "")


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (x86 `flags`, Arm `Features`); empty when unknown."""
    fields = _cpuinfo_first_processor()
    return frozenset((fields.get("flags") or fields.get("features") or "").split())


def vector_width(flags: frozenset[str] | None = None) -> str:
    """The widest x86 vector extension ("avx512", "avx2", "sse4_2"); empty when none is listed or not x86."""
    flags = cpu_flags() if flags is None else flags
    for name, flag in (("avx512", "avx512f"), ("avx2", "avx2"), ("sse4_2", "sse4_2")):
        if flag in flags:
            return name
    return ""


def cpu_kind() -> str:
    """What results repeat bit for bit on: machine, model and vector width ("x86_64 AMD EPYC [avx2]").
    Two EPYCs with one model name but other vector widths collected different demonstrations."""
    model = cpu_model() or platform.processor()
    width = vector_width()
    return " ".join(part for part in (platform.machine(), model, f"[{width}]" if width else "") if part)


def same_cpu_kind(first: str, second: str) -> bool:
    """Whether two `cpu_kind` strings name one kind; one written before the vector width was recorded
    (no "[...]") matches on machine and model alone."""
    def split(kind: str) -> tuple[str, str | None]:
        base, bracket, rest = kind.rpartition(" [")
        return (base, rest.rstrip("]")) if bracket and kind.endswith("]") else (kind, None)

    (base_a, width_a), (base_b, width_b) = split(first), split(second)
    return base_a == base_b and (width_a is None or width_b is None or width_a == width_b)


def native_bf16(flags: frozenset[str] | None = None) -> bool:
    """Whether bf16 matrix products run natively on this CPU (`flags`: default, this CPU's)."""
    return bool(NATIVE_BF16_FLAGS & (cpu_flags() if flags is None else flags))
