"""Traced programs kept across processes, so a warm start skips Python's tracing and lowering.

JAX's persistent compile cache (``posa_jax.compile_cache``) keys on the lowered program, so
every process still traces the policy through Flax and lowers it before the cache can serve
it. For ``configs/sim_grasp.py``'s train step that was 15 s of tracing and 4 s of lowering on
an H100 host, and 37 s and 11 s on 2 CPU cores, of a 29 s and a 49 s warm start
(docs/timings.md). ``cached_jit`` keeps the traced program instead, exported with
``jax.export`` beside the compile cache (``<cache>/traces``). A process that finds it
deserialises it, which needs no trace of the model, and JAX's compile cache then serves the
compiled program.

The key (``program_key``) holds everything the trace depends on: the program's name, a digest
of every ``posa_jax`` source file, the versions of Python, jax, jaxlib, flax and optax, the
backend and its devices, the resolved config, the arguments' tree, shapes, dtypes and
shardings, and the jit's shardings and donations. Change any of them and the program is traced
anew. ``POSA_TRACE_CACHE=0`` turns it off; so does a compile cache that is off.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
import sys
import tempfile

import jax

from posa_jax import compile_cache

_FORMAT = 1  # bump when what a file holds changes
# custom calls jax.export refuses by default for want of a compatibility guarantee; a trace
# kept here is read back only by the same versions on the same backend (the key holds both)
_LOCAL_CUSTOM_CALLS = tuple(f"__cudnn${n}" for n in (
    "fmhaSoftmax", "fmhaSoftmaxBackward", "fmhaSoftmaxDropout", "fmhaSoftmaxDropoutBackward",
    "fmhaScaleBiasSoftmax", "fmhaScaleBiasSoftmaxBackward", "fmhaScaleBiasSoftmaxDropout",
    "fmhaScaleBiasSoftmaxDropoutBackward", "fusion"))


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """sha256 over the path and bytes of every ``.py`` file of the ``posa_jax`` package."""
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    return h.hexdigest()


def enabled() -> bool:
    """``POSA_TRACE_CACHE``: unset or "1" on, "0" off."""
    return os.environ.get("POSA_TRACE_CACHE", "1").strip().lower() not in ("0", "false", "off")


def trace_dir() -> str | None:
    """``<compile cache>/traces``, or None when this cache (``enabled``) or the compile cache
    is off."""
    if not enabled():
        return None
    base = compile_cache.cache_dir()
    return None if base is None else os.path.join(base, "traces")


def _versions() -> dict:
    import flax
    import jaxlib
    import optax
    return dict(python=sys.version.split()[0], jax=jax.__version__,
                jaxlib=jaxlib.__version__, flax=flax.__version__, optax=optax.__version__)


def _leaf_key(x) -> str:
    sharding = getattr(x, "sharding", None)
    return f"{tuple(x.shape)}:{x.dtype}:{getattr(x, 'weak_type', False)}:{sharding}"


# config entries no trace reads (where the data lives): a change of them keeps the trace
_NOT_TRACED = (("data", "dir"),)


def program_key(name: str, config, args, jit_kwargs: dict, extra: str = "") -> str:
    """The cache key of program ``name`` traced for ``args`` (arrays or ShapeDtypeStructs);
    ``extra``: whatever else the caller's function closes over that the config does not
    determine."""
    from posa_jax.checkpoint import config_to_dict
    cfg = config_to_dict(config)
    for section, key in _NOT_TRACED:
        cfg.get(section, {}).pop(key, None)
    leaves, tree = jax.tree.flatten(args)
    devices = jax.devices()
    parts = dict(format=_FORMAT, name=name, source=source_digest(), versions=_versions(),
                 backend=jax.default_backend(), devices=[d.device_kind for d in devices],
                 x64=bool(jax.config.jax_enable_x64),
                 matmul_precision=str(jax.config.jax_default_matmul_precision),
                 config=cfg, extra=extra, tree=str(tree),
                 leaves=[_leaf_key(x) for x in leaves],
                 jit={k: str(v) for k, v in sorted(jit_kwargs.items())})
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _bind_cpu_lapack() -> None:
    """On the CPU, jaxlib binds its LAPACK kernels (``jnp.linalg.inv``'s getrf, ...) when
    it first lowers one. A program loaded from here lowers none, and its first LAPACK call
    then segfaulted (sim_grasp's train step, jaxlib 0.9.2). Lowering a 2x2 inverse binds
    them all."""
    if jax.default_backend() == "cpu":
        import jax.numpy as jnp
        jax.jit(jnp.linalg.inv).lower(jax.ShapeDtypeStruct((2, 2), jnp.float32))


def _flat_prefix(prefix, tree) -> list:
    """``prefix`` (a pytree prefix of ``tree``'s, e.g. one sharding per output) broadcast
    over ``tree``'s leaves, as a list in their order."""
    example = jax.tree.unflatten(tree, [0] * tree.num_leaves)
    full = jax.tree.map(lambda p, sub: jax.tree.map(lambda _: p, sub), prefix, example)
    return jax.tree.leaves(full)


def _abstract(x):
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None),
                                weak_type=getattr(x, "weak_type", False))


class CachedJit:
    """``jax.jit(fn, **jit_kwargs)``, called as ``fn`` is (``fn(*args)``, positional pytrees),
    whose trace comes from ``trace_dir()`` when it holds one for the same key, and is written
    there when it does not. ``source``: "loaded", "traced" (and stored) or "plain" (no cache:
    the plain jit). ``lower`` takes the same arguments."""

    def __init__(self, fn, name: str, config, args_like, extra: str = "", jit=jax.jit,
                 platforms: tuple[str, ...] | None = None, **jit_kwargs):
        self.name, self.source, self._jit_fn = name, "plain", jit
        self._fn, self._jit_kwargs, self._args_like = fn, jit_kwargs, args_like
        self._trees = [jax.tree.structure(a) for a in args_like]
        folder = trace_dir()
        self._jit, self._exported, self._plain = None, None, None
        if folder is not None:
            try:
                self._jit, self._out_tree, self.source = self._build(
                    fn, name, config, args_like, jit_kwargs, folder, extra, platforms)
            except Exception as err:  # noqa: BLE001 - any export failure: the plain jit
                self._fall_back(err)
        if self._jit is None:
            self._fall_back(None)
        self._checked = self._jit is None

    def _fall_back(self, err) -> None:
        """The plain jit from now on; ``err``: why the kept trace does not serve."""
        if err is not None:
            print(f"[trace_cache] {self.name}: not cached ({type(err).__name__}: {err}); "
                  "traced as usual", file=sys.stderr)
            self.source = "plain"
        self._jit, self._exported = None, None
        if self._plain is None:
            self._plain = self._jit_fn(self._fn, **self._jit_kwargs)

    def _build(self, fn, name, config, args_like, jit_kwargs, folder, extra, platforms):
        from jax import export
        jit_key = dict(jit_kwargs, platforms=platforms) if platforms else jit_kwargs
        key = program_key(name, config, args_like, jit_key, extra)
        path = os.path.join(folder, f"{name}-{key}.bin")
        loaded = None
        if os.path.exists(path):
            try:
                with open(path, "rb") as f:
                    blob = pickle.load(f)
                loaded = export.deserialize(blob["exported"]), blob["out_tree"]
            except Exception as err:  # noqa: BLE001 - a damaged file is traced anew
                print(f"[trace_cache] {name}: {path} unreadable ({type(err).__name__}: {err});"
                      " tracing anew", file=sys.stderr)
        if loaded is not None:
            (exported, out_tree), source = loaded, "loaded"
            _bind_cpu_lapack()
        else:
            trees = self._trees

            def flat_fn(*arg_leaves):
                out = fn(*[jax.tree.unflatten(t, a) for t, a in zip(trees, arg_leaves)])
                leaves, box["out_tree"] = jax.tree.flatten(out)
                return leaves

            box: dict = {}
            flat_like = [tuple(_abstract(x) for x in jax.tree.leaves(a)) for a in args_like]
            # the output's tree is known only once traced: the outer jit places it
            flat_jit = self._jit_fn(flat_fn, **{k: v for k, v in jit_kwargs.items()
                                          if k not in ("donate_argnums", "out_shardings")})
            checks = [export.DisabledSafetyCheck.custom_call(t) for t in _LOCAL_CUSTOM_CALLS]
            exported = export.export(flat_jit, platforms=platforms,
                                     disabled_checks=checks)(*flat_like)
            out_tree = box["out_tree"]
            blob = dict(exported=exported.serialize(), out_tree=out_tree)
            os.makedirs(folder, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-")
            with os.fdopen(fd, "wb") as f:
                pickle.dump(blob, f)
            os.replace(tmp, path)  # whole or absent: a reader never sees half a file
            source = "traced"
        outer_kwargs = dict(jit_kwargs)
        if outer_kwargs.get("out_shardings") is not None:
            outer_kwargs["out_shardings"] = _flat_prefix(outer_kwargs["out_shardings"], out_tree)
        outer = self._jit_fn(lambda *arg_leaves: exported.call(*arg_leaves), **outer_kwargs)
        self._exported = exported
        return outer, out_tree, source

    def _check(self, flat) -> None:
        """Lowers the kept program once before its first use: where that fails (the trace
        was kept for another platform, ...), the plain jit serves instead. Nothing has run
        yet then, so no donated buffer is lost."""
        if self._checked:
            return
        self._checked = True
        try:
            self._jit.lower(*flat)
        except Exception as err:  # noqa: BLE001 - the plain jit serves
            self._fall_back(err)

    def _flat(self, args):
        if len(args) != len(self._trees):
            raise TypeError(f"{self.name}: {len(args)} arguments, traced for "
                            f"{len(self._trees)}")
        out = []
        for i, (a, t) in enumerate(zip(args, self._trees)):
            leaves, tree = jax.tree.flatten(a)
            if tree != t:
                raise TypeError(f"{self.name}: argument {i} has another structure than the "
                                "one it was traced for")
            out.append(tuple(leaves))
        return out

    def __call__(self, *args):
        flat = self._flat(args) if self._jit is not None else None
        if flat is not None:
            self._check(flat)
        if self._jit is None:
            return self._plain(*args)
        return jax.tree.unflatten(self._out_tree, self._jit(*flat))

    def lower(self, *args):
        flat = self._flat(args) if self._jit is not None else None
        if flat is not None:
            self._check(flat)
        if self._jit is None:
            return self._plain.lower(*args)
        return self._jit.lower(*flat)

    def eval_shape(self):
        """The output's ``ShapeDtypeStruct``s for the arguments it was built for: read off
        the kept program where there is one (no trace), else ``jax.eval_shape``."""
        if self._exported is None:
            return jax.eval_shape(self._fn, *self._args_like)
        avals = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)
                 for a in self._exported.out_avals]
        return jax.tree.unflatten(self._out_tree, avals)


class cached_jit:  # noqa: N801 - used as jax.jit is
    """A ``CachedJit`` built at the first call (or ``lower``), from that call's arguments:
    ``cached_jit(fn, name, config, jit=nn_jit, in_shardings=..., donate_argnums=0)(*args)``.
    Every later call must pass arguments of the same tree, shapes and shardings."""

    def __init__(self, fn, name: str, config, extra: str = "", jit=jax.jit,
                 platforms: tuple[str, ...] | None = None, **jit_kwargs):
        self._args = (fn, name, config, extra, jit, platforms, jit_kwargs)
        self.program: CachedJit | None = None

    def _get(self, args) -> CachedJit:
        if self.program is None:
            fn, name, config, extra, jit, platforms, kw = self._args
            like = jax.tree.map(_abstract, args)
            self.program = CachedJit(fn, name, config, like, extra=extra, jit=jit,
                                     platforms=platforms, **kw)
        return self.program

    def __call__(self, *args):
        return self._get(args)(*args)

    def lower(self, *args):
        return self._get(args).lower(*args)

    def eval_shape(self, *args):
        """The output's shapes and dtypes for ``args`` (which fix the program, as a first
        call's do): no trace where the program was kept."""
        return self._get(args).eval_shape()


def sources(*fns: cached_jit) -> dict[str, str]:
    """``{program name: "traced" | "loaded" | "plain"}`` of the ``cached_jit``s built so far."""
    return {f.program.name: f.program.source for f in fns if f.program is not None}
