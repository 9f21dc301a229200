"""``conv_dtype="auto"``: bfloat16 convolutions only where this CPU runs them faster.

bf16 convolutions pay off on CPUs with bf16 units (Intel AMX, AVX512-BF16: faster updates) and
cost several times float32's on an AVX2-only CPU, where oneDNN emulates them. So ``auto`` first
reads the CPU's flags: without ``amx_bf16`` or ``avx512_bf16`` it is float32, with no probe.
With them, a short probe times Q's update pass (forward and backward at batch 32, NHWC) in
both precisions and picks bf16 only if it is at least 10% faster; the verdict is cached per
machine (CPU model, flags, torch version) in ``$XDG_CACHE_HOME/steer_torchrl/precision.json``
(``~/.cache`` by default), so later runs do not probe again.

Examples:
    >>> from steer_torchrl.models.precision import resolve_conv_dtype
    >>> resolve_conv_dtype("float32")  # an explicit choice is kept
    'float32'
    >>> resolve_conv_dtype("auto", flags=set())  # no bf16 units: float32, nothing probed
    'float32'
"""

from __future__ import annotations

import functools
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from steer_torchrl.atomic import atomic_write

__all__ = ["BF16_FLAGS", "cpu_bf16_flags", "probe_bf16_speedup", "resolve_conv_dtype"]

#: The CPU flags (``lscpu``, ``/proc/cpuinfo``) of hardware bf16 arithmetic.
BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
#: bf16 must be this much faster than float32 for ``auto`` to pick it.
MIN_SPEEDUP = 1.1


@functools.lru_cache(maxsize=1)  # RLConfig() resolves "auto" each time it is built
def _cpuinfo() -> tuple[str, frozenset[str]]:
    """The CPU's model name and flags (Linux ``/proc/cpuinfo``; elsewhere no flags)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            model = value.strip()
        elif key.strip() == "flags":
            flags = set(value.split())
            break
    return model, frozenset(flags)


def cpu_bf16_flags() -> set[str]:
    """This CPU's bf16 flags (empty on a CPU without bf16 units)."""
    return set(_cpuinfo()[1] & BF16_FLAGS)


def probe_bf16_speedup(repeats: int = 5) -> float:
    """float32 time / bf16 time of Q's update pass (forward + backward, batch 32, NHWC, one
    thread), medians of ``repeats`` after a warm-up; > 1 means bf16 is faster."""
    from steer_torchrl.models.cnn import PaperCNN

    times = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x = torch.rand(32, 6, 144, 192).contiguous(memory_format=torch.channels_last)
        for dtype in ("float32", "bfloat16"):
            torch.manual_seed(0)
            net = PaperCNN(head="q", dropout=0.0).to_channels_last().set_conv_dtype(dtype)
            runs = []
            for i in range(repeats + 1):
                t0 = time.perf_counter()
                net(x.to(torch.bfloat16) if dtype == "bfloat16" else x).sum().backward()
                if i:  # the first pass picks oneDNN's kernels
                    runs.append(time.perf_counter() - t0)
            times[dtype] = statistics.median(runs)
    finally:
        torch.set_num_threads(threads)
    return times["float32"] / times["bfloat16"]


def _cache_path() -> Path:
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "steer_torchrl" / "precision.json"


def resolve_conv_dtype(
    choice: str, *, flags: set[str] | None = None, cache: Path | None = None
) -> str:
    """``choice`` itself, or for ``"auto"`` the precision this machine runs faster.

    Args:
        choice: ``"auto"``, ``"float32"`` or ``"bfloat16"``.
        flags: the CPU's bf16 flags (default: read from the CPU).
        cache: the verdict cache file (default: see the module docstring).
    """
    if choice != "auto":
        return choice
    model, all_flags = _cpuinfo()
    flags = all_flags & BF16_FLAGS if flags is None else set(flags)
    if not flags:
        return "float32"
    cache = cache or _cache_path()
    key = f"{model} | {' '.join(sorted(flags))} | torch {torch.__version__}"
    try:
        known = json.loads(cache.read_text())
    except (OSError, ValueError):
        known = {}
    if key not in known:
        speedup = probe_bf16_speedup()
        known[key] = {
            "conv_dtype": "bfloat16" if speedup >= MIN_SPEEDUP else "float32",
            "bf16_speedup": round(speedup, 3),
        }
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(cache, json.dumps(known, indent=1))
        except OSError:
            pass  # a read-only home: probe again next time
    return known[key]["conv_dtype"]
