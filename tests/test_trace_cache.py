"""posa_jax.trace_cache: a traced program kept on disk, loaded by a later caller, keyed on what
the trace depends on."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from posa_jax import trace_cache
from posa_jax.config import base_config


@struct.dataclass
class State:
    w: jnp.ndarray
    count: jnp.ndarray


def step(state, batch):
    """A state (custom pytree) and a dict in, the new state and a metrics dict out."""
    loss = jnp.mean((batch["x"] @ state.w - batch["y"]) ** 2)
    grad = jax.grad(lambda w: jnp.mean((batch["x"] @ w - batch["y"]) ** 2))(state.w)
    return State(state.w - 0.1 * grad, state.count + 1), {"loss": loss, "norm": jnp.sum(grad ** 2)}


def inputs(n=8):
    rng = np.random.default_rng(0)
    state = State(jnp.asarray(rng.normal(size=(3, 2)), jnp.float32), jnp.zeros((), jnp.int32))
    batch = {"x": jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
             "y": jnp.asarray(rng.normal(size=(n, 2)), jnp.float32)}
    return state, batch


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("POSA_TRACE_CACHE", raising=False)
    return tmp_path / "traces"


def run(fn, n=8, steps=3):
    state, batch = inputs(n)
    out = []
    for _ in range(steps):
        state, m = fn(state, batch)
        out.append(m)
    return state, out


def test_a_second_caller_loads_the_trace_and_computes_the_same(cache):
    cfg = base_config()
    ref_state, ref = run(jax.jit(step))
    first = trace_cache.cached_jit(step, "toy_step", cfg, donate_argnums=0)
    s1, m1 = run(first)
    assert first.program.source == "traced" and len(os.listdir(cache)) == 1
    second = trace_cache.cached_jit(step, "toy_step", cfg, donate_argnums=0)
    s2, m2 = run(second)
    assert second.program.source == "loaded"
    assert isinstance(s2, State) and set(m2[0]) == {"loss", "norm"}
    for a, b, c in zip(jax.tree.leaves(ref_state), jax.tree.leaves(s1), jax.tree.leaves(s2)):
        np.testing.assert_allclose(a, b, rtol=1e-6)
        np.testing.assert_array_equal(b, c)  # the same program, traced or loaded
    np.testing.assert_allclose([m["loss"] for m in m2], [m["loss"] for m in ref], rtol=1e-6)


def test_a_change_of_config_shape_or_name_traces_anew(cache):
    cfg = base_config()
    run(trace_cache.cached_jit(step, "toy_step", cfg))
    other = base_config()
    other.optim.lr = 1.0
    f = trace_cache.cached_jit(step, "toy_step", other)
    run(f)
    assert f.program.source == "traced"
    g = trace_cache.cached_jit(step, "toy_step", cfg)
    run(g, n=16)
    assert g.program.source == "traced"
    where = base_config()
    where.data.dir = "elsewhere"  # where the data lives is not part of any trace
    h = trace_cache.cached_jit(step, "toy_step", where)
    run(h)
    assert h.program.source == "loaded"
    assert len(os.listdir(cache)) == 3
    with pytest.raises(TypeError, match="argument 1 has another structure"):
        h(inputs()[0], {"x": inputs()[1]["x"]})


def test_a_damaged_file_is_traced_anew_and_the_cache_can_be_switched_off(cache, monkeypatch,
                                                                          capsys):
    cfg = base_config()
    run(trace_cache.cached_jit(step, "toy_step", cfg))
    (path,) = cache.iterdir()
    path.write_bytes(b"not a trace")
    f = trace_cache.cached_jit(step, "toy_step", cfg)
    _, m = run(f)
    assert f.program.source == "traced" and "unreadable" in capsys.readouterr().err
    assert np.isfinite(float(m[-1]["loss"]))
    monkeypatch.setenv("POSA_TRACE_CACHE", "0")
    off = trace_cache.cached_jit(step, "toy_step", cfg)
    run(off)
    assert off.program.source == "plain"


def test_shapes_come_off_a_kept_trace_without_tracing(cache):
    cfg = base_config()
    traced = []

    def counted(state, batch):
        traced.append(1)
        return step(state, batch)

    state, batch = inputs()
    run(trace_cache.cached_jit(counted, "toy_step", cfg))
    n = len(traced)
    again = trace_cache.cached_jit(counted, "toy_step", cfg)
    shapes = again.eval_shape(state, batch)
    assert again.program.source == "loaded" and len(traced) == n  # no trace of ``counted``
    want = jax.eval_shape(step, state, batch)
    assert jax.tree.structure(shapes) == jax.tree.structure(want)
    assert [(x.shape, x.dtype) for x in jax.tree.leaves(shapes)] == \
        [(x.shape, x.dtype) for x in jax.tree.leaves(want)]


def test_a_trace_kept_for_another_platform_falls_back_to_the_plain_jit(cache, capsys):
    """A kept program that does not lower here (exported for CUDA, called on the CPU) is
    replaced by the plain jit before anything runs: the results are the plain jit's."""
    cfg = base_config()
    ref_state, ref = run(jax.jit(step))
    f = trace_cache.cached_jit(step, "toy_step", cfg, platforms=("cuda",), donate_argnums=0)
    s, m = run(f)
    assert f.program.source == "plain" and "not cached" in capsys.readouterr().err
    for a, b in zip(jax.tree.leaves(ref_state), jax.tree.leaves(s)):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    np.testing.assert_allclose([x["loss"] for x in m], [x["loss"] for x in ref], rtol=1e-6)


CHILD = """
import sys, jax, jax.numpy as jnp, numpy as np
from posa_jax import trace_cache
from posa_jax.config import base_config

def step(k, x):  # a LAPACK call (getrf), as the policy's camera inverse makes
    return jnp.linalg.inv(k) @ x

f = trace_cache.cached_jit(step, "inverse", base_config())
k = jnp.asarray([[2.0, 1.0], [0.5, 3.0]], jnp.float32)
out = f(k, jnp.ones((2, 3), jnp.float32))
print(f.program.source, np.asarray(out).round(5).tolist())
"""


def test_a_fresh_process_runs_a_loaded_program_with_lapack_calls(cache):
    """The second process lowers no LAPACK op of its own before it runs the loaded program:
    without trace_cache binding them, its first getrf call segfaulted (jaxlib 0.9.2, CPU)."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    runs = [subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True,
                           text=True, timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    (src1, out1), (src2, out2) = [r.stdout.strip().split(" ", 1) for r in runs]
    assert (src1, src2) == ("traced", "loaded") and out1 == out2
