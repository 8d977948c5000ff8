"""Trained policies from disk: a checkpoint path (or ``expert`` / ``random``) -> ``Loaded``.

    loaded = loading.resolve_policy("runs/quickstart/posa", env, replan_every=10)
    loaded.policy, loaded.params, loaded.tokenizer

What evaluation, task evaluation, recovery demos and the diagnostics share: reading a run's
saved config and export folder, checking it fits the env before any compile, and building the
policy with its chunk-inpainting prefix. Nothing here compiles.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any

import jax
import ml_collections
import numpy as np

from posa_jax import checkpoint as ckpt_lib
from posa_jax import policies
from posa_jax.config import eval_defaults, with_defaults
from posa_jax.models import policy as policy_lib
from posa_jax.sim.defaults import sim_config
from posa_jax.sim.env import ACTION_DIM, STATE_DIM, GraspEnv
from posa_jax.tokenizer import ByteTokenizer, make_tokenizer


@dataclasses.dataclass
class Loaded:
    """A policy ready to roll out. ``arch_key``: policies with the same key share one compiled
    rollout (the model, the losses, the prefix, the replanning period and the dataset
    statistics, which the rollout holds as constants)."""

    label: str
    policy: Any
    params: Any
    tokenizer: Any
    arch_key: str

    def parts(self) -> tuple[Any, Any, Any]:
        """(policy, params, tokenizer): what a rollout takes."""
        return self.policy, self.params, self.tokenizer


def load_checkpoint(path: str):
    """(config, export folder) of a workdir or its export/ folder; nothing is compiled. The
    saved config comes merged over today's defaults (``config.with_defaults``), with an
    ``eval`` section of ``eval_defaults`` where it was saved without one."""
    folder = os.path.join(path, "export") if os.path.isdir(os.path.join(path, "export")) else path
    if not os.path.isfile(os.path.join(folder, "config.json")):
        raise FileNotFoundError(f"{path} is not a trained run: no config.json in {folder}")
    saved = ckpt_lib.read_json(os.path.join(folder, "config.json"))
    config = with_defaults(dict(saved, eval=saved.get("eval", {})),
                           {"eval": eval_defaults(), "sim": sim_config()})
    return config, folder


def sim_of(config) -> ml_collections.ConfigDict:
    """The world a checkpoint's ``config`` was trained in: its ``sim`` section, or, for a
    config without one (``configs/tiny.py``), the defaults at the model's image size."""
    if "sim" in config:
        return config.sim
    sim = sim_config()
    sim.image_size = int(config.model.image_size)
    return sim


def check_env_compatible(config, env: GraspEnv, path: str) -> None:
    """ValueError naming each mismatch between a checkpoint's model and the env (before any
    compile)."""
    m = config.model
    want = dict(num_cameras=len(env.cfg.camera_names), image_size=env.height,
                action_dim=ACTION_DIM, state_dim=STATE_DIM)
    diffs = [f"model.{k}: checkpoint {m[k]} vs env {v}" for k, v in want.items() if m[k] != v]
    if diffs:
        raise ValueError(f"checkpoint {path} does not fit this env:\n  " + "\n  ".join(diffs)
                         + "\nevaluate with the sim config it was trained for (--config)")


def build_learned(config, folder: str, env: GraspEnv, replan_every: int,
                  prefix: tuple[int, str] | None = None) -> Loaded:
    """The ``LearnedPolicy`` of an export folder, labelled with its run's folder name;
    ``prefix`` (steps, schedule) of its chunk inpainting, default ``eval_defaults``'s."""
    prefix = prefix or prefix_of()
    tokenizer = make_tokenizer(config)
    model = policy_lib.build_policy(config, tokenizer(config.model.end_query)[0])
    like = jax.eval_shape(lambda r: policy_lib.init_params(model, r), jax.random.key(0))
    _, params, stats = ckpt_lib.load_export(folder, like)
    pol = policies.LearnedPolicy(env, model, stats, replan_every, prefix_steps=prefix[0],
                                 prefix_schedule=prefix[1])
    arch = json.dumps(ckpt_lib.config_to_dict(config)["model"], sort_keys=True) + \
        json.dumps(config.loss.to_dict(), sort_keys=True, default=str) + f"prefix={prefix}" + \
        f"replan={int(replan_every)}" + f"stats={stats_digest(stats)}"
    label = os.path.basename(os.path.normpath(folder.replace("/export", "")))
    return Loaded(label, pol, params, tokenizer, arch)


def stats_digest(stats) -> str:
    """A digest of a checkpoint's dataset statistics (nested dicts of arrays and numbers): two
    runs of one architecture trained on different data differ in it, so they do not share a
    compiled rollout, which bakes the statistics in."""
    h = hashlib.sha1()
    for path, leaf in sorted(jax.tree_util.tree_leaves_with_path(stats),
                             key=lambda kv: jax.tree_util.keystr(kv[0])):
        a = np.asarray(leaf)
        h.update(jax.tree_util.keystr(path).encode() + str(a.dtype).encode()
                 + str(a.shape).encode() + np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def prefix_of(config=None) -> tuple[int, str]:
    """(``config.eval.prefix_steps``, ``prefix_schedule``); no config: ``eval_defaults``'
    (-1: the whole overlap, ``LearnedPolicy``)."""
    ev = eval_defaults() if config is None else config.eval
    return int(ev.prefix_steps), str(ev.prefix_schedule)


def resolve_policy(spec: str, env: GraspEnv, replan_every: int,
                   prefix: tuple[int, str] | None = None) -> Loaded:
    """The policy of a checkpoint path (a workdir or its export/), or of ``expert`` /
    ``random``; ``prefix``: ``LearnedPolicy``'s inpainted prefix (steps, schedule;
    ``build_learned``)."""
    prefix = prefix or prefix_of()
    if spec in ("expert", "random"):
        pol = policies.ExpertPolicy(env) if spec == "expert" else policies.RandomPolicy(env)
        return Loaded(spec, pol, None, ByteTokenizer(), spec)
    config, folder = load_checkpoint(spec)
    check_env_compatible(config, env, spec)
    return build_learned(config, folder, env, replan_every, prefix)
