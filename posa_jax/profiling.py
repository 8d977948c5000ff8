"""Where a compiled step's device time goes: a profiler trace of a few calls, summed by kernel.

    from posa_jax.profiling import profile_calls
    summary = profile_calls(lambda: step(state, batch), calls=10)

``profile_calls`` runs ``fn`` ``calls`` times under ``jax.profiler.trace`` and reads the trace
back with ``jax.profiler.ProfileData``. From the accelerator planes (``/device:GPU:N``) it
reports, per call: the wall time, the kernels launched, the kernels' summed time (their busy
share of the wall time; the rest is launch gaps and host work), and the ops that took the
most time, by XLA op name (``hlo_op``) with their numbers stripped, so all ``fusion.N`` count
as one. Kernels inside a command buffer (a CUDA graph) all carry the buffer's op name, so
they are also summed by their own kernel name (``top_kernels``) and by what they are
(``by_class``: matmul, attention, convolution, reduction, elementwise, copy, other). On a host
without an accelerator plane it returns the wall time alone.
"""

from __future__ import annotations

import collections
import glob
import re
import tempfile
import time

import jax


def _op_kind(name: str) -> str:
    """'loop_fusion.12' -> 'loop_fusion'; 'cutlass_80_tensorop_...' kernels keep their name."""
    return re.sub(r"[._]\d+$", "", name.split(":")[0])


# (class, pattern on the lower-cased kernel name), first match wins
_CLASSES = (
    ("attention", r"flash|fmha|attention|sdpa"),
    ("convolution", r"conv(?!ert)|implicit_gemm"),
    ("matmul", r"gemm|cutlass|xmma|cublas|dot|matmul|triton_gemm"),
    ("reduction", r"reduce|reduction|scatter|sort|argmax|cub::"),
    ("copy", r"copy|memcpy|memset|transpose|concatenate|dynamic_update_slice|pad"),
    ("elementwise", r"loop_|fusion|select|convert|broadcast|add|multiply"),
)


def kernel_class(name: str) -> str:
    """What a kernel is, from its name: 'matmul', 'attention', 'convolution', 'reduction',
    'copy', 'elementwise' or 'other'."""
    low = name.lower()
    for cls, pattern in _CLASSES:
        if re.search(pattern, low):
            return cls
    return "other"


def _top(total: collections.Counter, count: collections.Counter, busy_ns: float, calls: int,
         top: int, key: str) -> list[dict]:
    return [{key: k, "ms_per_call": v / 1e6 / calls, "launches_per_call": count[k] / calls,
             "share": v / busy_ns} for k, v in total.most_common(top)]


def summarize(planes, calls: int, wall_s: float, top: int = 15) -> dict:
    """The kernel totals of ``planes`` (ProfileData planes) over ``calls`` calls."""
    kernels, busy_ns = 0, 0.0
    by_op, count_by_op = collections.Counter(), collections.Counter()
    by_kernel, count_by_kernel = collections.Counter(), collections.Counter()
    by_class, count_by_class = collections.Counter(), collections.Counter()
    streams = set()
    device_planes = [p for p in planes if p.name.startswith("/device:")]
    for plane in device_planes:
        for line in plane.lines:
            if not line.name.startswith("Stream"):
                continue
            for ev in line.events:
                stats = dict(ev.stats)
                op = stats.get("hlo_op") or ev.name
                kind = _op_kind(str(op))
                by_op[kind] += ev.duration_ns
                count_by_op[kind] += 1
                kernel = _op_kind(str(ev.name))
                by_kernel[kernel] += ev.duration_ns
                count_by_kernel[kernel] += 1
                by_class[kernel_class(kernel)] += ev.duration_ns
                count_by_class[kernel_class(kernel)] += 1
                kernels += 1
                busy_ns += ev.duration_ns
                streams.add((plane.name, line.name))
    out = dict(calls=calls, wall_ms_per_call=1e3 * wall_s / calls,
               device_planes=[p.name for p in device_planes])
    if not kernels:
        return out
    out.update(kernels_per_call=kernels / calls, kernel_ms_per_call=busy_ns / 1e6 / calls,
               busy_fraction=busy_ns / 1e9 / wall_s, streams=len(streams),
               mean_kernel_us=busy_ns / 1e3 / kernels,
               top_ops=_top(by_op, count_by_op, busy_ns, calls, top, "op"),
               top_kernels=_top(by_kernel, count_by_kernel, busy_ns, calls, top, "kernel"),
               by_class=_top(by_class, count_by_class, busy_ns, calls, len(_CLASSES) + 1,
                             "class"))
    return out


def profile_calls(fn, calls: int = 10, top: int = 15) -> dict:
    """Runs ``fn()`` (one warm-up call, then ``calls`` traced ones, blocking on the last
    result) and returns ``summarize``'s dict."""
    jax.block_until_ready(fn())
    folder = tempfile.mkdtemp(prefix="kernel_profile_")
    with jax.profiler.trace(folder):
        t0 = time.perf_counter()
        for _ in range(calls):
            out = fn()
        jax.block_until_ready(out)
        wall = time.perf_counter() - t0
    files = glob.glob(f"{folder}/**/*.xplane.pb", recursive=True)
    if not files:
        return dict(calls=calls, wall_ms_per_call=1e3 * wall / calls, device_planes=[])
    data = jax.profiler.ProfileData.from_file(files[0])
    return summarize(list(data.planes), calls, wall, top)
