"""Where a compiled step's device time goes: a profiler trace of a few calls, summed by kernel.

    from posa_jax.profiling import profile_calls
    summary = profile_calls(lambda: step(state, batch), calls=10)

``profile_calls`` runs ``fn`` ``calls`` times under ``jax.profiler.trace`` and reads the trace
back with ``jax.profiler.ProfileData``. From the accelerator planes (``/device:GPU:N``) it
reports, per call: the wall time, the kernels launched, the kernels' summed time (their busy
share of the wall time; the rest is launch gaps and host work), and the ops that took the
most time, by XLA op name (``hlo_op``) with their numbers stripped, so all ``fusion.N`` count
as one. On a host without an accelerator plane it returns the wall time alone.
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


def summarize(planes, calls: int, wall_s: float, top: int = 15) -> dict:
    """The kernel totals of ``planes`` (ProfileData planes) over ``calls`` calls."""
    kernels, busy_ns = 0, 0.0
    by_op: collections.Counter = collections.Counter()
    count_by_op: collections.Counter = collections.Counter()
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
               top_ops=[dict(op=k, ms_per_call=v / 1e6 / calls,
                             launches_per_call=count_by_op[k] / calls,
                             share=v / busy_ns) for k, v in by_op.most_common(top)])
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
