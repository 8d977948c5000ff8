"""Speed of the paper configuration on one GPU, with the PyTorch peer measured in the same run.

    python -m experiments.bench_policy [--out experiments/results/bench_policy.json] [--quick]

(a) encoders: our CLIP-B/16 vision + DINOv2-B/14 on 2 camera images (batch 1) vs
    transformers' CLIPVisionModel + Dinov2Model in PyTorch eager, bf16 and fp32, random
    weights, same sizes; (b) the full policy call (2 cameras, 10 flow steps) at batch 1 and 32;
(c) the train step at batch 16 and 64: samples/s, images/s, MFU from XLA's counted FLOPs,
peak device memory. ``--quick`` shrinks everything to run on a CPU in a minute.
"""

from __future__ import annotations

import argparse
import json
import os
import time


import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import posa_jax  # noqa: E402,F401
from posa_jax.config import ATTENTION_MODULES, load_config_file  # noqa: E402
from posa_jax.models import policy as P  # noqa: E402
from posa_jax.models.vit import ViT  # noqa: E402
from posa_jax.profiling import kernel_counts, op_names, profile_calls  # noqa: E402
from posa_jax.provenance import provenance  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec  # noqa: E402
from posa_jax.train import data_mesh, initial_state  # noqa: E402
from posa_jax.training import make_optimizer, make_train_step  # noqa: E402

PEAK_BF16 = {"H100": 989e12, "H200": 989e12}  # dense bf16 tensor-core peak, SXM
START = time.perf_counter()
END_QUERY_IDS = [49406, 320, 49407]  # a 3-token end-effector query in CLIP ids (BOS, one, EOS)


def log(msg):
    print(f"[bench_policy +{time.perf_counter() - START:.0f} s] {msg}", flush=True)


def log_profile(what: str, profile: dict, digits: int, scopes: int, per: str = "") -> None:
    """One line of ``profile_calls``' summary: kernels, their time against the wall, by class
    and by the busiest ``scopes`` model scopes (nothing where no device plane was traced)."""
    if "kernel_ms_per_call" not in profile:
        return
    ms = lambda v: f"{v:.{digits}f}"  # noqa: E731
    log(f"{what}: {profile['kernels_per_call']:.0f} kernels, "
        f"{ms(profile['kernel_ms_per_call'])} ms of kernels in "
        f"{ms(profile['wall_ms_per_call'])} ms{per}; by class "
        + ", ".join(f"{t['class']} {ms(t['ms_per_call'])}" for t in profile["by_class"])
        + "; by scope " + ", ".join(f"{t['scope']} {ms(t['ms_per_call'])}"
                                    for t in profile.get("by_scope", [])[:scopes]))


def host_params(init_fn, *args, seed: int = 0):
    """Random parameters of ``init_fn(*args)``'s shapes, drawn with numpy on the host: weights
    N(0, 0.02), norm scales 1, biases 0. Timing does not depend on the values; drawing them
    this way skips compiling the (per-parameter RNG) init program."""
    shapes = jax.eval_shape(init_fn, *args)
    rng = np.random.default_rng(seed)

    def draw(path, s):
        name = str(path[-1]) if path else ""
        if "scale" in name:
            return jnp.ones(s.shape, s.dtype)
        if "bias" in name:
            return jnp.zeros(s.shape, s.dtype)
        return jnp.asarray((0.02 * rng.standard_normal(s.shape)).astype(s.dtype))

    return jax.tree_util.tree_map_with_path(draw, shapes)


def _flops(stage) -> float:
    cost = stage.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", 0.0)) if cost else 0.0


def program_stats(lowered, compiled, hlo: str, seconds: float) -> dict:
    """FLOPs of one call as XLA counts them on the program before its GPU passes (``flops``;
    the compiled program's own count, ``compiled_flops``, leaves out the dots that became
    library calls), the achieved rate at ``seconds`` per call, and the kernel counts of its
    HLO text ``hlo`` (``profiling.kernel_counts``: ``entry``, and ``loop:<name>`` for each
    while-loop body the entry runs, e.g. the flow's Euler steps)."""
    flops = _flops(lowered)
    return dict(flops=flops, compiled_flops=_flops(compiled),
                achieved_tflops=flops / seconds / 1e12 if flops else None,
                kernels=kernel_counts(hlo))


def timed(fn, *args, repeats=30, warmup=3):
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def load_config(quick: bool):
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs",
                        "tiny.py" if quick else "paper.py")
    return load_config_file(path)


def bench_encoders(config, attention_impl, repeats):
    out = {}
    size = config.model.image_size
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, size, size, 3)), jnp.float32)
    for dtype_name, dtype in (("bf16", jnp.bfloat16), ("fp32", jnp.float32)):
        impl = attention_impl if dtype_name == "bf16" else "xla"
        clip = ViT(**config.model.clip_vision.to_dict() | {"attention_impl": impl}, dtype=dtype)
        dino = ViT(**config.model.dino.to_dict() | {"attention_impl": impl}, dtype=dtype)
        pc = host_params(clip.init, jax.random.key(0), x)
        pd = host_params(dino.init, jax.random.key(1), x, seed=1)
        fn = jax.jit(lambda a, b, im: (clip.apply(a, im)["patch_tokens"],
                                       dino.apply(b, im)["patch_tokens"]))
        lowered = fn.lower(pc, pd, x)
        compiled = lowered.compile()
        log(f"encoders {dtype_name}: compiled")
        med, p90 = timed(compiled, pc, pd, x, repeats=repeats)
        out[f"jax_{dtype_name}_ms"] = 1e3 * med
        out[f"jax_{dtype_name}_p90_ms"] = 1e3 * p90
        out[f"jax_{dtype_name}_program"] = program_stats(lowered, compiled,
                                                         compiled.as_text(), med)
        log(f"encoders {dtype_name}: {1e3 * med:.2f} ms")
    return out


def bench_torch_encoders(config, repeats):
    try:
        import torch
        from transformers import CLIPVisionConfig, CLIPVisionModel, Dinov2Config, Dinov2Model
    except Exception as err:  # noqa: BLE001
        return {"torch_error": repr(err)}
    if not torch.cuda.is_available():
        return {"torch_error": "no CUDA for torch"}
    cv, dv = config.model.clip_vision, config.model.dino
    clip = CLIPVisionModel(CLIPVisionConfig(
        hidden_size=cv.width, num_hidden_layers=cv.depth, num_attention_heads=cv.num_heads,
        intermediate_size=cv.mlp_dim, image_size=cv.image_size, patch_size=cv.patch_size))
    dino = Dinov2Model(Dinov2Config(
        hidden_size=dv.width, num_hidden_layers=dv.depth, num_attention_heads=dv.num_heads,
        mlp_ratio=dv.mlp_dim // dv.width, image_size=518, patch_size=dv.patch_size))
    out = {"torch": torch.__version__}
    size = config.model.image_size
    for name, dtype in (("bf16", torch.bfloat16), ("fp32", torch.float32)):
        c, d = clip.to("cuda", dtype).eval(), dino.to("cuda", dtype).eval()
        x = torch.randn(2, 3, size, size, device="cuda", dtype=dtype)
        with torch.inference_mode():
            for _ in range(3):
                c(pixel_values=x), d(pixel_values=x)
            torch.cuda.synchronize()
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                c(pixel_values=x).last_hidden_state, d(pixel_values=x).last_hidden_state
                torch.cuda.synchronize()
                ts.append(time.perf_counter() - t0)
        out[f"torch_eager_{name}_ms"] = 1e3 * float(np.median(ts))
        log(f"torch encoders {name}: {out[f'torch_eager_{name}_ms']:.2f} ms")
    del clip, dino
    torch.cuda.empty_cache()
    return out


def synthetic_batch(config, b):
    m = config.model
    rng = np.random.default_rng(0)
    k = np.array([[m.image_size, 0, m.image_size / 2], [0, m.image_size, m.image_size / 2],
                  [0, 0, 1]], np.float32)
    pose = np.eye(4, dtype=np.float32)
    pose[2, 3] = -1.0
    return dict(
        images=rng.integers(0, 255, (b, m.num_cameras, m.image_size, m.image_size, 3), np.uint8),
        tokens=np.tile(np.arange(m.text.context_length, dtype=np.int32) % 300 + 1, (b, 1)),
        state=rng.normal(size=(b, m.state_dim)).astype(np.float32),
        actions=rng.normal(size=(b, m.chunk, m.action_dim)).astype(np.float32),
        action_mask=np.ones((b, m.chunk), bool),
        ee_pos=rng.uniform(-0.2, 0.2, (b, 3)).astype(np.float32),
        task_point=rng.uniform(-0.2, 0.2, (b, 3)).astype(np.float32),
        task_valid=np.ones((b,), bool),
        cam_K=np.broadcast_to(k, (b, m.num_cameras, 3, 3)).copy(),
        cam_pose=np.broadcast_to(pose, (b, m.num_cameras, 4, 4)).copy())


def peak_bytes():
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="experiments/results/bench_policy.json")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--attention", default="cudnn", help="bf16 attention implementation of "
                    "the --attention_modules")
    # The vision encoders only: with cuDNN in all four the paper call took 12.91 ms against
    # 10.28 ms (H100, results/gpu/step_h100_3a6611e): cuDNN refuses the text's 77 and 3 tokens
    # and the flow's short sequences, which then run padded to 64.
    ap.add_argument("--attention_modules", default="clip_vision,dino",
                    help=f"comma-separated subset of {','.join(ATTENTION_MODULES)}; the others "
                    "keep XLA's attention")
    ap.add_argument("--train-batches", default="64,16", help="train-step batch sizes")
    # the kernels outside the model's scopes (the per-leaf update and grad norm, the losses)
    # were 2,163 of the paper train step's 6,950 at batch 64, 9.2 of its 111 ms (H100, 5f7d03d)
    ap.add_argument("--flat", action="store_true", help="the train step with the flat "
                    "optimizer (config.optim.flat)")
    ap.add_argument("--key_multiple", type=int, default=1, help="the sampler's step-cache "
                    "keys zero-padded to this multiple before its loop (sample_actions)")
    ap.add_argument("--token_multiple", type=int, default=0, help="config.model.token_multiple: "
                    "0 pads an odd token sequence once before each transformer's blocks where "
                    "its attention is cuDNN's, 1 pads around each attention call")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--compile_only", action="store_true", help="the policy calls compiled and "
                    "their kernels counted, not timed (e.g. the paper config on a CPU)")
    ap.add_argument("--hlo_dir", default="", help="write each policy call's compiled HLO "
                    "there, as <name>.hlo.txt (to read its kernels offline)")
    ap.add_argument("--only", default="", help="comma-separated subset of: encoders, call1, "
                    "train, call1_qkv, call1_unrolled, call1_nocache, call1_nostep, call32, train_rest "
                    "(default: all, in "
                    "that order)")
    args = ap.parse_args()
    repeats = 5 if args.quick else args.repeats
    config = load_config(args.quick)
    config.train.compute_dtype = "bfloat16"
    config.optim.flat = bool(args.flat)
    config.model.token_multiple = int(args.token_multiple)
    impl = "xla" if args.quick else args.attention
    cudnn_modules = [m for m in args.attention_modules.split(",") if m]
    if set(cudnn_modules) - set(ATTENTION_MODULES):
        raise SystemExit(f"--attention_modules={args.attention_modules}: valid names are "
                         f"{', '.join(ATTENTION_MODULES)}")
    for name in cudnn_modules:
        config.model[name].attention_impl = impl
    dev = jax.devices()[0]
    res = dict(provenance(), config="tiny" if args.quick else "paper", attention_impl=impl,
               compile_only=bool(args.compile_only), optim_flat=bool(args.flat),
               token_multiple=int(args.token_multiple), attention_modules=cudnn_modules,
               batch_images_per_sample=2)
    print(json.dumps(res), flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)

    def save():  # after every section: a run cut short keeps what it measured
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)

    only = {x.strip() for x in args.only.split(",") if x.strip()}
    wanted = lambda name: not only or name in only  # noqa: E731
    if wanted("encoders"):
        log("encoders")
        res["encoders"] = bench_encoders(config, impl, repeats)
        res["encoders"].update(bench_torch_encoders(config, repeats) if not args.quick else {})
        print(json.dumps(res["encoders"]), flush=True)
        save()

    model = P.build_policy(config, END_QUERY_IDS)
    params = host_params(lambda r: P.init_params(model, r), jax.random.key(0))
    res["params"] = int(sum(x.size for x in jax.tree.leaves(params)))
    log(f"paper policy: {res['params']:,} parameters drawn")
    res["policy_call"], res["train_step"] = {}, {}

    def policy_call(b: int, unroll: bool, cache: bool = True, fused: bool = False,
                    steps: bool = True):
        mdl = model
        if fused:  # the same parameters through one matmul per attention's projections
            cfg = config.copy_and_resolve_references()
            cfg.model.fused_qkv = True
            mdl = P.build_policy(cfg, END_QUERY_IDS)
        call = jax.jit(lambda p, o, r: P.sample_actions(mdl, p, o, r, unroll=unroll,
                                                        cache_memory=cache, cache_steps=steps,
                                                        key_multiple=args.key_multiple))
        obs = {k: jnp.asarray(v) for k, v in synthetic_batch(config, b).items()
               if k in P.OBS_KEYS}
        lowered = call.lower(params, obs, jax.random.key(1))
        compiled = lowered.compile()
        name = (f"batch{b}" + ("_unrolled" if unroll else "") + ("" if cache else "_nocache")
                + ("_qkv" if fused else "") + ("" if steps or not cache else "_nostep"))
        log(f"policy call {name}: compiled")
        hlo = compiled.as_text()
        if args.hlo_dir:
            os.makedirs(args.hlo_dir, exist_ok=True)
            with open(os.path.join(args.hlo_dir, f"{name}.hlo.txt"), "w") as f:
                f.write(hlo)
        meta = dict(flow_steps=config.loss.flow_steps, unrolled=unroll, memory_cache=cache,
                    step_cache=cache and steps,
                    step_key_multiple=args.key_multiple)
        if args.compile_only:
            res["policy_call"][name] = dict(meta, fused_qkv=fused, batch=b,
                                            kernels=kernel_counts(hlo))
            log(f"policy call {name}: kernels {res['policy_call'][name]['kernels']}")
            return
        # timed through the jit, as a caller calls it: on an H100 the AOT object's own calls
        # ran at 60 ms against a 27 ms train step (results/gpu/step_h100_78cf1bf)
        med, p90 = timed(call, params, obs, jax.random.key(1), repeats=repeats)
        aot_med, _ = timed(compiled, params, obs, jax.random.key(1), repeats=repeats)
        # where the call's time goes: its kernels' summed time against the wall (the calls
        # are queued back to back here, so the wall is the rate's, not the latency's)
        profile = profile_calls(lambda: call(params, obs, jax.random.key(1)), calls=10,
                                op_names=op_names(hlo))
        res["policy_call"][name] = dict(median_ms=1e3 * med, p90_ms=1e3 * p90,
                                        aot_object_median_ms=1e3 * aot_med, **meta,
                                        program=program_stats(lowered, compiled, hlo, med),
                                        profile=profile)
        log_profile(f"policy call {name}", profile, 2, 10, " a call")
        log(f"policy call {name}: {1e3 * med:.2f} ms (p90 {1e3 * p90:.2f}); through the AOT "
            f"object {1e3 * aot_med:.2f} ms")

    tx = make_optimizer(config.optim, params)
    step = jax.jit(make_train_step(model, config, tx), donate_argnums=0)
    kind = next((k for k in PEAK_BF16 if k in dev.device_kind), None)

    def train_step(b: int):
        state = initial_state(params, tx, 0, NamedSharding(data_mesh(), PartitionSpec()))
        batch = {k: jnp.asarray(v) for k, v in synthetic_batch(config, b).items()}
        lowered = step.lower(state, batch)
        compiled = lowered.compile()
        log(f"train step batch {b}: compiled")
        # the calls go through the jit, as posa_jax.train's do
        state, _ = step(state, batch)
        jax.block_until_ready(state)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            state, metrics = step(state, batch)
            jax.block_until_ready(metrics["loss"])
            ts.append(time.perf_counter() - t0)
        med = float(np.median(ts))
        hlo = compiled.as_text()
        prog = program_stats(lowered, compiled, hlo, med)
        holder = [state]

        def one_step():  # the donated state carried from call to call
            holder[0], m = step(holder[0], batch)
            return m["loss"]

        # where the step's time goes, by kernel class and model scope
        profile = profile_calls(one_step, calls=3, op_names=op_names(hlo))
        entry = dict(step_ms=1e3 * med, samples_per_s=b / med, images_per_s=2 * b / med,
                     flops_per_step=prog["flops"], compiled_flops=prog["compiled_flops"],
                     peak_bytes=peak_bytes(), kernels=prog["kernels"], profile=profile)
        log_profile(f"train step batch {b}", profile, 1, 12)
        if kind and prog["flops"]:
            entry["mfu"] = prog["flops"] / med / PEAK_BF16[kind]
        res["train_step"][f"batch{b}"] = entry
        log(f"train step batch {b}: {1e3 * med:.1f} ms, {2 * b / med:.0f} images/s, "
            f"MFU {entry.get('mfu')}")

    # the targets first (batch-1 call, batch-64 step), then the rest
    train_batches = [8] if args.quick else [int(x) for x in args.train_batches.split(",")]
    jobs = [("call1", lambda: policy_call(1, False)),
            ("train", lambda: train_step(train_batches[0])),
            ("call1_qkv", lambda: policy_call(1, False, fused=True)),
            ("call1_unrolled", lambda: policy_call(1, True)),
            ("call1_nocache", lambda: policy_call(1, False, cache=False)),
            ("call1_nostep", lambda: policy_call(1, False, steps=False)),
            ("call32", lambda: policy_call(32, False))]
    jobs += [("train_rest", lambda b=b: train_step(b)) for b in train_batches[1:]]
    for name, job in jobs:
        if wanted(name):
            job()
            save()
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
