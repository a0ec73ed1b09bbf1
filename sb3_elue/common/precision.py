"""Mixed precision of the updates (``autocast``): the modes, their check, and whether this machine gains from one."""

import functools
import statistics
import time
import warnings

import torch as th

# The names of the mixed-precision modes (``autocast``) and the dtype each runs the matmuls in
AUTOCAST_DTYPES = {"bf16": th.bfloat16}

# A warning when a matmul in the autocast dtype takes this many times as long as in fp32: the dtype is emulated
# there (bf16 on an AMD EPYC of the Zen 3 line, without AVX512-BF16 or AMX: 18 times slower at 128 x 128, 65 at
# 256 x 256, where a Xeon's AMX makes it 3.6 times faster), so the updates would run slower, not faster
# (docs/benchmarks.md, "Mixed precision").
SLOW_AUTOCAST_RATIO = 1.5
_PROBE_SIZE = 128  # large enough that the kernel, not the dispatch, dominates; small enough to cost milliseconds
_PROBE_REPEATS = 5


def check_autocast(autocast: str | None) -> None:
    """``autocast`` is None (fp32) or a name of ``AUTOCAST_DTYPES``."""
    if autocast is not None and autocast not in AUTOCAST_DTYPES:
        raise ValueError(
            f"autocast must be None (fp32 throughout) or one of {sorted(AUTOCAST_DTYPES)} (the networks' matmuls in "
            f"that dtype, fp32 weights and losses), got {autocast!r}."
        )


def _median_matmul_seconds(a: th.Tensor, b: th.Tensor) -> float:
    a @ b  # the first call of a dtype may build its kernel
    times = []
    for _ in range(_PROBE_REPEATS):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return statistics.median(times)


@functools.cache
def cpu_matmul_time_ratio(dtype: th.dtype) -> float:
    """Time of a square matmul in ``dtype`` over its time in fp32 on this CPU (measured once per process)."""
    generator = th.Generator().manual_seed(0)  # its own: the probe must not move the seeded global stream
    a, b = (th.randn(_PROBE_SIZE, _PROBE_SIZE, generator=generator) for _ in range(2))
    fp32 = _median_matmul_seconds(a, b)
    return _median_matmul_seconds(a.to(dtype), b.to(dtype)) / max(fp32, 1e-9)


def warn_if_autocast_is_slow(autocast: str | None, device: th.device) -> None:
    """A UserWarning where ``autocast``'s dtype is much slower than fp32 on this CPU (other devices: not checked)."""
    if autocast is None or device.type != "cpu":
        return
    ratio = cpu_matmul_time_ratio(AUTOCAST_DTYPES[autocast])
    if ratio > SLOW_AUTOCAST_RATIO:
        warnings.warn(
            f"autocast={autocast!r}: on this CPU a matmul in {autocast} takes {ratio:.0f} times as long as in fp32 "
            f"(no native {autocast} instructions, e.g. AVX512-BF16 or AMX), so the updates will run slower, not "
            f"faster. Pass autocast=None here; {autocast} pays on CPUs with those instructions and on GPUs.",
            UserWarning,
            stacklevel=2,
        )
