"""The configuration schema: one place that names every key a run may set.

Config files under ``configs/`` start from ``base_config()`` and override values; the command
line overrides them again (``--config.train.batch_size=64``). ``validate_config`` rejects keys the
schema does not know (a typo would otherwise be ignored silently) and values of the wrong type,
naming the key and the valid alternatives.

Sections:
  model   the policy's architecture (encoders, anchor head, flow transformer, refine mode)
  loss    anchor-loss and flow-loss constants and the ablation switches
  optim   AdamW, schedule, clipping, anchor-only warm-up, per-module freezing
  train   batch size, steps, precision, logging and checkpoint cadence
  data    where the RLDS dataset is and how it is read
  pretrained  local Hugging Face folders for CLIP and DINOv2 weights
Other sections (``sim``, ``data``, ``eval``) belong to the world and the pipeline; their
schemas live with their modules and are merged in by the config files that use them.
"""

from __future__ import annotations

import difflib
import importlib.util
import os
from collections.abc import Mapping
from typing import Any

import ml_collections

REFINE_MODES = ("union", "task", "end", "max", "none")
# the model sections with an ``attention_impl`` key (the kernel of each transformer's attention)
ATTENTION_MODULES = ("text", "clip_vision", "dino", "flow")
REFINE_GATES = ("soft", "hard", "hard_relative")
BACKBONES = ("dino", "clip")


def vit_config(style: str, image_size: int, patch_size: int, width: int, depth: int,
               num_heads: int, mlp_dim: int, embed_dim: int = 0) -> ml_collections.ConfigDict:
    """Keyword arguments of ``posa_jax.models.vit.ViT`` (see its docstring)."""
    return ml_collections.ConfigDict(dict(
        style=style, image_size=image_size, patch_size=patch_size, width=width, depth=depth,
        num_heads=num_heads, mlp_dim=mlp_dim, embed_dim=embed_dim,
        layer_norm_eps=1e-5 if style == "clip" else 1e-6, layer_scale_init=1.0,
        attention_impl="xla"))  # "cudnn": fused attention on GPU (bf16)


def text_config(vocab_size: int, context_length: int, width: int, depth: int, num_heads: int,
                mlp_dim: int, embed_dim: int, eos_token_id: int) -> ml_collections.ConfigDict:
    """Keyword arguments of ``posa_jax.models.text.TextEncoder``."""
    return ml_collections.ConfigDict(dict(
        vocab_size=vocab_size, context_length=context_length, width=width, depth=depth,
        num_heads=num_heads, mlp_dim=mlp_dim, embed_dim=embed_dim, eos_token_id=eos_token_id,
        layer_norm_eps=1e-5, attention_impl="xla"))


def load_config_file(path: str) -> ml_collections.ConfigDict:
    """``get_config()`` of a config file, as ``--config path`` loads it."""
    spec = importlib.util.spec_from_file_location(
        "posa_config_" + os.path.basename(str(path)).removesuffix(".py"), path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.get_config()


def base_config() -> ml_collections.ConfigDict:
    """The schema with the `tiny` values: a CPU-sized policy on 32 px images."""
    c = ml_collections.ConfigDict()
    c.seed = 0

    c.model = ml_collections.ConfigDict()
    m = c.model
    m.image_size = 32              # H = W of every camera image
    m.num_cameras = 2              # head, wrist
    m.state_dim = 17
    m.action_dim = 17
    m.chunk = 30                   # action chunk H
    m.relative_actions = False     # chunks relative to the observed state (posa_jax.actions)
    # relative chunks normalised per chunk step k (stats ``relative_action_steps``), not one
    # scale per dimension: the executed first steps then span the unit range the later ones do
    m.chunk_step_stats = False
    # "joint": the 17-D action, executed as joint targets; "ee": TCP position + top-down yaw +
    # gripper relative to the observed TCP, per-step statistics, executed through IK
    # (posa_jax.actions.Codec)
    m.action_mode = "joint"
    m.position_code = False        # fixed 2-D sin-cos code on the refined tokens (after M)
    m.keypoints = False            # soft-argmax + peak tokens read off the anchor maps
    m.keypoints_3d = False         # ... with their rays' world points (camera K and pose)
    m.oracle = False               # privileged: the target's grasp point as a token (diagnostic)
    m.oracle_yaw = True            # ... and its grasp yaw (False: the position alone)
    m.grasp_head = False           # the oracle's grasp predicted from the task map's features
    m.grasp_hidden = 128           # ... its MLP width (posa_jax.models.grasp)
    m.grasp_frame = "world"        # ... "world": the grasp yaw (reads the hand's yaw too);
    #                                "hand": the turn still to make, from the images alone;
    #                                "scene": the grasp yaw from the images alone
    m.grasp_cameras = ()           # ... the cameras it reads, by index (empty: all of them)
    m.grasp_teacher = False        # ... True: in training the flow reads the demo's grasp (with
    #                                the noise below) in place of the head's, as the oracle does
    m.grasp_noise_m = 0.0          # ... training noise on the point the flow reads (metres)
    m.grasp_noise_rad = 0.0        # ... and on its yaw (radians)
    m.tokenizer = "byte"           # "byte" (ByteTokenizer) or "clip" (pretrained.clip folder)
    m.end_query = "gripper"        # the end-effector query text f_e
    m.vision_backbone = "dino"     # "dino": DINOv2 tokens are refined; "clip": CLIP's (LIBERO)
    m.refine = "union"             # how M_task and M_end combine before F_ref = M * F_DINO
    m.refine_gate = "soft"         # "hard": F_ref = 1[M > refine_threshold] * F_DINO;
    #                                "hard_relative": 1[M > refine_threshold * max_patches(M)]
    m.refine_threshold = 0.5       # the hard gates' cut on the combined map
    m.refine_stop_gradient = False # True: the action loss does not reach the maps through F_ref
    m.refine_mask_input = False    # True (hard gates): DINOv2 also sees only the kept patches
    m.state_token = True           # False: the flow does not see the proprioceptive state
    # every transformer's blocks as one lax.scan over their stacked parameters (same parameter
    # layout, same numbers to rounding; the compiler sees one block per stack: a shorter
    # compile, posa_jax.models.vit.scan_blocks)
    m.scan_layers = False
    # every attention's projections from one input (q, k, v; the flow's memory k, v) as one
    # matmul over their kernels side by side (same parameter layout, same numbers to the
    # matmul's rounding: posa_jax.models.vit.fused_dense)
    m.fused_qkv = False
    # the tokens each transformer appends once before its blocks (text, ViTs; the flow's
    # memory), masked as keys and sliced off after: 0 pads an odd sequence by one where the
    # attention is cuDNN's, so cuDNN runs unpadded inside (same numbers:
    # posa_jax.models.vit.stream_padding); 1 leaves the padding to each attention call
    m.token_multiple = 0
    m.text = text_config(vocab_size=258, context_length=77, width=32, depth=1, num_heads=2,
                         mlp_dim=64, embed_dim=32, eos_token_id=257)
    m.clip_vision = vit_config("clip", 32, 8, width=32, depth=1, num_heads=2, mlp_dim=64,
                               embed_dim=32)
    m.dino = vit_config("dinov2", 32, 8, width=32, depth=1, num_heads=2, mlp_dim=64)
    m.anchor = ml_collections.ConfigDict(dict(dim=32, num_heads=2, bias_init=-2.0))
    # adaln: tau and the non-visual tokens also modulate every block (adaLN-Zero; ours)
    m.flow = ml_collections.ConfigDict(dict(width=32, depth=2, num_heads=2, mlp_ratio=4,
                                            dropout=0.0, causal=False, adaln=False,
                                            attention_impl="xla"))

    # Local Hugging Face folders (configs/paper.py); empty = random initialisation.
    c.pretrained = ml_collections.ConfigDict(dict(clip="", dino=""))

    c.loss = ml_collections.ConfigDict()
    lo = c.loss
    lo.alpha = 0.5                 # L_anchor = alpha * L_f + (1 - alpha) * L_c
    lo.lam = 1.0                   # L_total = L_action + lam * L_anchor
    lo.focal_gamma = 2.0
    lo.focal_reduction = "mean"    # or "target_mass" (posa_jax.losses)
    lo.sigma_task = 0.1            # fraction of the image's shorter side
    lo.sigma_end = 1.0 / 15.0
    lo.pos_threshold = 0.7         # positive patches: F > 0.7
    lo.log_tau_init = -2.302585    # tau = exp(theta) = 0.1 at init
    lo.flow_beta_a = 1.5
    lo.flow_beta_b = 1.0
    lo.flow_t_min = 0.001
    lo.flow_t_max = 1.0
    # The paper's Beta(1.5, 1) comes from pi0/openpi/SmolVLA, whose Beta favours noisy times
    # (their t = 1 is noise); in the paper's own equation tau = 1 is data. True (default)
    # samples 1 - tau: more mass near noise, pi0's emphasis, where the chunk's dependence on
    # the observation is learned. False reads the table literally (more mass near data); on
    # the CPU models it learns far less of the scene (experiments/results/flow_time_cpu.json).
    lo.flow_time_mirror = True
    lo.flow_steps = 10             # Euler steps at inference
    # ours: |soft-argmax of the maps - the projected target point|, added to L_anchor with this
    # weight (0: off, the paper's loss)
    lo.keypoint_weight = 0.0
    # ours: squared error of the grasp head (model.grasp_head) against the demo's grasp
    lo.grasp_weight = 1.0
    # Ablations (paper Table 4): each switch removes one piece from the computed graph.
    lo.use_anchor_loss = True
    lo.use_contrastive = True
    lo.use_end_branch = True

    c.optim = ml_collections.ConfigDict()
    o = c.optim
    o.lr = 3e-4
    o.b1 = 0.95
    o.b2 = 0.999
    o.eps = 1e-8
    o.weight_decay = 1e-6
    o.warmup_steps = 2000
    o.total_steps = 200_000        # cosine decay horizon
    o.min_lr_ratio = 0.0
    o.clip_norm = 1.0
    o.anchor_warmup_steps = 20_000  # anchor-loss-only stage before joint training
    o.freeze = ""                  # comma-separated top-level modules: "dino,clip_vision,text"
    # True: the optimizer on one raveled vector (posa_jax.training; a shorter compile). Off by
    # default: on the CPU (jaxlib 0.9.2) the sim_grasp step with it segfaults when loaded from
    # the compile cache, a stack overflow in XLA's loader (docs/timings.md)
    o.flat = False
    # > 0: lr, the warm-ups and the EMA decay above are stated for this batch, and a run at
    # another train.batch_size keeps their schedule in samples (posa_jax.train.scale_to_batch)
    o.reference_batch = 0
    o.lr_scaling = "linear"        # how lr follows the batch: "linear" or "sqrt"

    c.data = ml_collections.ConfigDict()
    c.data.dir = "data_dir"        # TFDS data dir written by `python -m posa_jax.data.generate`
    c.data.name = "posa_sim_grasp"
    c.data.block_episodes = 16     # shuffle block (episodes decoded together); 0: full shuffle
    c.data.prefetch = 2            # batches built ahead by a host thread
    c.data.decode_threads = 0      # threads decoding episodes ahead (0: in the batch thread)
    c.data.skip_bad_episodes = False  # True: scan the splits at start, leave unreadable ones out
    # where the training windows are cut (posa_jax.data.resident): "host" (numpy, host threads),
    # "device" (the split resident on the device, windows gathered by compiled code), "auto"
    # (device when the split fits device_budget_gb, host otherwise and on the CPU backend)
    c.data.loader = "auto"
    c.data.device_budget_gb = 0.0  # 0: half the accelerator's memory

    c.train = ml_collections.ConfigDict()
    t = c.train
    t.batch_size = 16
    t.num_steps = 200_000
    t.compute_dtype = "float32"    # "bfloat16": bf16 compute, fp32 params
    t.log_every = 50
    t.checkpoint_every = 1000
    t.keep_checkpoints = 3
    t.val_every = 1000
    t.val_batches = 4
    t.wandb = False
    t.wandb_project = "posa-jax"
    t.distributed = False          # multi-host: jax.distributed.initialize() first
    t.max_seconds = 0.0            # > 0: checkpoint and stop after this long (resume later)
    # > 0: the schedule in epochs of the training windows: num_steps and optim.total_steps
    # become ceil(num_epochs * windows / batch_size) (the resolved values are saved)
    t.num_epochs = 0.0
    t.ema_decay = 0.0              # > 0: an EMA of the weights is kept and exported
    t.shift_pixels = 0             # > 0: random-shift augmentation by up to this many pixels
    t.strict_resume = False        # True: stop at an unreadable checkpoint (no fallback)
    t.steps_per_dispatch = 1       # > 1: that many steps in one compiled lax.scan (fewer launches)
    # steps the host queues before it reads a step's metrics (at least one dispatch's)
    t.metrics_lag = 4
    t.init_on_host = False         # True: the random init compiled and run on the host's CPU
    return c


def _keys(cfg: ml_collections.ConfigDict, prefix: str = "") -> dict[str, object]:
    out = {}
    for k, v in cfg.items():
        name = f"{prefix}{k}"
        if isinstance(v, ml_collections.ConfigDict):
            out.update(_keys(v, name + "."))
        else:
            out[name] = v
    return out


# the evaluation conditions (posa_jax.sim.scene.CONDITIONS; a test keeps the two equal)
CONDITIONS = ("basic", "unseen_background", "unseen_lighting", "distractors", "unseen_objects")


def eval_defaults() -> ml_collections.ConfigDict:
    """The ``eval`` section read by ``posa_jax.evaluate`` (here so that configs do not import
    the evaluator)."""
    return ml_collections.ConfigDict(dict(
        conditions=",".join(CONDITIONS), trials=100, replan_every=10, videos=2,
        output="", max_batch=1024, objects=(),  # objects: targets; () = the condition's
        prefix_steps=-1, prefix_schedule="exp",  # previous chunk inpainted (LearnedPolicy)
        blank_images=False,  # the image-blanked check: learned policies see flat grey images
        expert=True))  # the quickstart judges the scripted expert beside its policy


def with_defaults(saved: Mapping[str, Any],
                  sections: Mapping[str, ml_collections.ConfigDict] | None = None
                  ) -> ml_collections.ConfigDict:
    """A saved config (a run's config.json) merged over today's defaults, once, at load: every
    key ``base_config`` (and ``sections``, e.g. ``{"eval": eval_defaults()}``, for the sections
    the saved config has) defines is there, with the saved value where there is one, so code
    reads ``config.model.x`` without a fallback for runs saved before ``x`` existed. Keys the
    schema no longer has are kept."""
    def merge(default, value):
        if isinstance(default, Mapping) and isinstance(value, Mapping):
            out = dict(default)
            out.update({k: merge(default.get(k), v) for k, v in value.items()})
            return out
        return value

    defaults = base_config().to_dict()
    for name, section in (sections or {}).items():
        if name in saved:
            defaults[name] = section.to_dict()
    return ml_collections.ConfigDict(merge(defaults, dict(saved)))


def generate_defaults(data: ml_collections.ConfigDict | None = None) -> ml_collections.ConfigDict:
    """The ``generate`` section read by ``posa_jax.data.generate``. With a config's ``data``
    section, the demos are written where the trainer reads them (``data_dir`` and ``name`` are
    references to ``data.dir`` and ``data.name``); without one, nothing is written."""
    g = ml_collections.ConfigDict()
    g.objects = ()                 # target objects; () = the condition's default targets
    g.demos_per_cell = 8           # protocol: 25 grid cells x this many demos per object
    g.first_seed = 0               # inside posa_jax.sim.scene.TRAIN_SEEDS
    g.num_episodes = 0             # > 0: only the first N protocol tasks
    g.batch_size = 256             # envs per compiled rollout
    g.data_dir = data.get_ref("dir") if data is not None else ""  # "": write nothing
    g.name = data.get_ref("name") if data is not None else "posa_sim_grasp"
    g.overwrite = False
    g.task = ""                    # a posa_jax.sim.tasks name (box_long, place_side,
    #                                carrot_plate): that task's demos instead of grasps
    g.yaw_noise = 0.0              # > 0: DART-style executed-yaw perturbations (sim.expert)
    return g


def validate_config(cfg: ml_collections.ConfigDict,
                    schema: ml_collections.ConfigDict | None = None) -> None:
    """Raise ``ValueError`` for keys of ``cfg`` under the model/loss/optim/train sections that the
    schema does not define, for values of the wrong type, and for invalid enum values."""
    schema = base_config() if schema is None else schema
    known = _keys(schema)
    sections = {k.split(".")[0] for k in known if "." in k}
    for key, value in _keys(cfg).items():
        if key.split(".")[0] not in sections:
            continue
        if key not in known:
            near = difflib.get_close_matches(key, list(known), n=3)
            raise ValueError(f"unknown config key {key!r}" +
                             (f"; did you mean {', '.join(map(repr, near))}?" if near else
                              f"; valid keys of that section: "
                              f"{sorted(k for k in known if k.startswith(key.rsplit('.', 1)[0]))}"))
        ref = known[key]
        numeric = (int, float)
        if isinstance(ref, bool) != isinstance(value, bool) or (
                not isinstance(ref, bool) and isinstance(ref, numeric)
                and not isinstance(value, numeric)) or (isinstance(ref, str)
                                                        and not isinstance(value, str)):
            raise ValueError(f"config key {key!r} expects {type(ref).__name__}, "
                             f"got {value!r} ({type(value).__name__})")
    m = cfg.model
    if m.refine not in REFINE_MODES:
        raise ValueError(f"config.model.refine={m.refine!r}; valid: {REFINE_MODES}")
    if m.refine_gate not in REFINE_GATES:
        raise ValueError(f"config.model.refine_gate={m.refine_gate!r}; valid: {REFINE_GATES}")
    if not 0.0 < m.refine_threshold < 1.0:
        raise ValueError(f"config.model.refine_threshold={m.refine_threshold!r}: the hard gate "
                         f"cuts a map in [0, 1], so give a value strictly between 0 and 1")
    if m.refine_mask_input and (m.refine_gate == "soft" or m.vision_backbone != "dino"):
        raise ValueError("config.model.refine_mask_input=True blanks DINOv2's input outside a "
                         "hard gate's cut: set config.model.refine_gate to 'hard' or "
                         "'hard_relative' and config.model.vision_backbone='dino'")
    from posa_jax.losses import FOCAL_REDUCTIONS  # jax-importing: only when validating
    reduction = cfg.loss.focal_reduction
    if reduction not in FOCAL_REDUCTIONS:
        raise ValueError(f"config.loss.focal_reduction={reduction!r}; valid: "
                         f"{', '.join(FOCAL_REDUCTIONS)}")
    if m.chunk_step_stats and not m.relative_actions:
        raise ValueError("config.model.chunk_step_stats=True normalises relative action "
                         "chunks per step; set config.model.relative_actions=True as well")
    from posa_jax.data.resident import LOADERS
    if cfg.data.loader not in LOADERS:
        raise ValueError(f"config.data.loader={cfg.data.loader!r}; valid: {', '.join(LOADERS)}")
    from posa_jax.actions import ACTION_MODES
    if m.action_mode not in ACTION_MODES:
        raise ValueError(f"config.model.action_mode={m.action_mode!r}; valid: "
                         f"{', '.join(ACTION_MODES)}")
    for key in ("steps_per_dispatch", "metrics_lag"):
        if int(cfg.train.get(key, 1)) < 1:
            raise ValueError(f"config.train.{key}={cfg.train[key]!r} must be >= 1")
    if not 0.0 <= cfg.train.ema_decay < 1.0:
        raise ValueError(f"config.train.ema_decay={cfg.train.ema_decay!r} must be in [0, 1) "
                         f"(0: no EMA)")
    if cfg.optim.get("lr_scaling", "linear") not in ("linear", "sqrt"):
        raise ValueError(f"config.optim.lr_scaling={cfg.optim.lr_scaling!r}; valid: 'linear', "
                         "'sqrt'")
    if int(cfg.optim.get("reference_batch", 0)) < 0:
        raise ValueError(f"config.optim.reference_batch={cfg.optim.reference_batch!r} must be "
                         ">= 0 (0: lr, warm-ups and EMA decay used as given)")
    if m.vision_backbone not in BACKBONES:
        raise ValueError(f"config.model.vision_backbone={m.vision_backbone!r}; valid: {BACKBONES}")
    if cfg.train.compute_dtype not in ("float32", "bfloat16"):
        raise ValueError(f"config.train.compute_dtype={cfg.train.compute_dtype!r}; "
                         "valid: 'float32', 'bfloat16'")
    if "sim" in cfg and int(cfg.sim.image_size) != int(m.image_size):
        raise ValueError(f"config.sim.image_size={cfg.sim.image_size} differs from "
                         f"config.model.image_size={m.image_size}: the policy would be judged on "
                         "images of another size than it sees; set both to the same value")
    if m.grasp_frame not in ("world", "hand", "scene"):
        raise ValueError(f"config.model.grasp_frame={m.grasp_frame!r}; valid: 'world', "
                         "'hand', 'scene'")
    cams = tuple(m.grasp_cameras)
    if any(not 0 <= int(i) < int(m.num_cameras) for i in cams) or len(set(cams)) != len(cams):
        raise ValueError(f"config.model.grasp_cameras={cams}: distinct camera indices in "
                         f"[0, {m.num_cameras}) (0 is the head camera), or () for all")
    if m.grasp_head and cfg.loss.grasp_weight <= 0:
        raise ValueError("config.model.grasp_head=True needs config.loss.grasp_weight > 0 "
                         "(the head learns only from that loss)")
    for name in ("clip_vision", "dino"):
        v = m[name]
        if m.image_size % v.patch_size:
            raise ValueError(f"config.model.image_size={m.image_size} is not a multiple of "
                             f"config.model.{name}.patch_size={v.patch_size}")
