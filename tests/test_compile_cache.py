"""The persistent compilation cache the CLIs turn on (posa_jax.compile_cache)."""

import os
import subprocess
import sys

from posa_jax import compile_cache

PROGRAM = """
import sys, jax, jax.numpy as jnp
from posa_jax import compile_cache
print(compile_cache.enable(min_compile_seconds=0.0))
f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum() * float(sys.argv[1]))
print(float(f(jnp.ones((8, 8)))))
"""


def run(env, scale="1.5"):
    return subprocess.run([sys.executable, "-c", PROGRAM, scale], env=env, capture_output=True,
                          text=True, check=True).stdout.split()


def test_second_process_reads_what_the_first_wrote(tmp_path):
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "xla")}
    env.pop("POSA_COMPILATION_CACHE", None)
    where, value = run(env)
    assert where == str(tmp_path / "xla")
    first = sorted(os.listdir(where))
    assert first, "nothing was written to the cache"
    assert run(env) == [where, value]
    assert sorted(os.listdir(where)) == first  # same program: loaded, not written again
    run(env, scale="2.5")  # another program: one more entry
    assert len(os.listdir(where)) > len(first)


def test_switched_off(monkeypatch):
    monkeypatch.setenv("POSA_COMPILATION_CACHE", "0")
    assert compile_cache.cache_dir() is None
    assert compile_cache.enable() is None
    monkeypatch.delenv("POSA_COMPILATION_CACHE")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert compile_cache.cache_dir() == os.path.expanduser(compile_cache.DEFAULT_DIR)
