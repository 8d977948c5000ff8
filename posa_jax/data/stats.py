"""Normalisation statistics of states and actions: compute once, save as JSON, (un)normalise.

``stats.json`` (written beside each dataset version; the trainer copies it beside every
checkpoint so a policy is always unnormalised with the statistics it was trained on)::

    {"format": 1, "split": "train", "num_episodes": N, "num_steps": M, "std_floor": 1e-3,
     "state":  {"mean": [S], "std": [S], "min": [S], "max": [S], "q01": [S], "q99": [S]},
     "action": {... [A] ...},
     "relative_action": {... [A] ...}, "relative_action_steps": {... [K][A] ...},
     "ee_action_steps": {... [K][5] ...}}

``relative_action`` (``posa_jax.actions``) covers every (step t, chunk offset k) pair the loader
builds: action[t + k] minus the state at t in action layout, for k < ``chunk``.
``relative_action_steps`` holds the same pairs per chunk offset k (fields [chunk][A]): a
relative target one step ahead spreads over millimetres, one 29 steps ahead over decimetres,
so one scale per dimension leaves the first steps of a chunk (the ones executed before the
next replan) at a few hundredths of a unit (``config.model.chunk_step_stats``).
``ee_action_steps`` holds the end-effector chunks of ``config.model.action_mode="ee"`` per chunk
offset (``posa_jax.actions.ee_relative_chunks``: TCP position, yaw and gripper commands
relative to the observed TCP).

Statistics are per dimension over every step of the episodes given, in float64, then stored
as JSON floats (``std`` is the population standard deviation, ``q01``/``q99`` the 1st/99th
percentiles with numpy's default linear interpolation).

Normalisation is ``(x - mean) / max(std, std_floor)``. The floor keeps a dimension that hardly
moves in the demos (a fixed rotation component, a gripper that never opens) from turning tiny
deviations into huge inputs; such a dimension is just centred. ``unnormalize`` is its exact
inverse with the same floor, which is stored in the JSON so both sides agree.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from posa_jax import actions as actions_lib

FORMAT = 1
FIELDS = ("mean", "std", "min", "max", "q01", "q99")


def array_stats(x: np.ndarray) -> dict[str, list]:
    """x [N, D] (or [N, K, D]) -> {mean, std, min, max, q01, q99} over N: (nested) lists of
    floats [D] (or [K][D]), computed in float64."""
    x = np.asarray(x, np.float64)
    if x.ndim not in (2, 3) or x.shape[0] == 0:
        raise ValueError(f"statistics need a non-empty [N, D] or [N, K, D] array, got shape "
                         f"{x.shape}")
    values = {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0),
              "q01": np.quantile(x, 0.01, axis=0), "q99": np.quantile(x, 0.99, axis=0)}
    return {k: values[k].tolist() for k in FIELDS}


def compute_stats(episodes: Sequence[Mapping[str, Any]], split: str = "train",
                  std_floor: float = actions_lib.STD_FLOOR, chunk: int = 30) -> dict:
    """Statistics of ``state`` [T, S] and ``action`` [T, A] over all steps of ``episodes``,
    and of the ``chunk``-step relative action chunks (``posa_jax.actions``)."""
    states = [np.asarray(episodes[i]["state"]) for i in range(len(episodes))]
    actions = [np.asarray(episodes[i]["action"]) for i in range(len(episodes))]
    if not states:
        raise ValueError("cannot compute statistics of zero episodes")
    out = {"format": FORMAT, "split": split, "num_episodes": len(states),
           "num_steps": int(sum(len(s) for s in states)), "std_floor": float(std_floor),
           "state": array_stats(np.concatenate(states)),
           "action": array_stats(np.concatenate(actions))}
    if states[0].shape[-1] == actions_lib.STATE_DIM and actions[0].shape[-1] == \
            actions_lib.ACTION_DIM:
        rel = np.concatenate([actions_lib.relative_chunks(s, a, chunk).reshape(
            len(a), chunk, -1) for s, a in zip(states, actions)])              # [N, K, A]
        out["relative_action"] = array_stats(rel.reshape(-1, rel.shape[-1]))
        out["relative_action_steps"] = array_stats(rel)
        out["relative_chunk"] = int(chunk)
        ee = np.concatenate([actions_lib.ee_relative_chunks(s, a, chunk)
                             for s, a in zip(states, actions)])                # [N, K, 5]
        out[actions_lib.EE_STATS] = array_stats(ee)
    return out


def save_stats(stats: Mapping[str, Any], path: str) -> str:
    """Writes ``stats`` as JSON to ``path`` (via a temporary file, then rename); returns path."""
    validate_stats(stats)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(stats, f, indent=1)
    os.replace(tmp, path)
    return path


def load_stats(path: str) -> dict:
    """Reads a ``stats.json`` (a file, or a folder holding one); validates its fields."""
    if os.path.isdir(path):
        path = os.path.join(path, "stats.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no normalisation statistics at {path!r}; they are written "
                                f"beside the dataset by posa_jax.data.rlds.write_episodes and "
                                f"copied beside each checkpoint by the trainer")
    with open(path) as f:
        stats = json.load(f)
    validate_stats(stats, path)
    return stats


def validate_stats(stats: Mapping[str, Any], where: str = "stats") -> None:
    """Raises ``ValueError`` if a state/action entry misses a field or has ragged widths."""
    for key in ("state", "action"):
        entry = stats.get(key)
        if not isinstance(entry, Mapping) or any(f not in entry for f in FIELDS):
            raise ValueError(f"{where}: {key!r} must hold {list(FIELDS)}; got {entry!r:.200}")
        widths = {len(entry[f]) for f in FIELDS}
        if len(widths) != 1:
            raise ValueError(f"{where}: {key!r} fields have different widths {sorted(widths)}")


def scale(stats: Mapping[str, Any], key: str) -> np.ndarray:
    """The divisor ``normalize`` uses for ``key``: max(std, std_floor), float32 [D] ([K, D])."""
    return actions_lib.mean_scale(stats[key], stats.get("std_floor", actions_lib.STD_FLOOR))[1]


def normalize(x, stats: Mapping[str, Any], key: str):
    """(x - mean) / max(std, floor) for ``key`` (e.g. 'state', 'action'); x [..., D], or
    x [..., K, D] for the per-step ``relative_action_steps``.

    Plain arithmetic, so x may be a numpy or a jax array; the result has x's array type and
    float32 for float32 input.
    """
    mean, scale = actions_lib.mean_scale(stats[key], stats.get("std_floor", actions_lib.STD_FLOOR))
    _check_width(x, mean, key)
    return (x - mean) / scale


def unnormalize(x, stats: Mapping[str, Any], key: str):
    """Inverse of ``normalize``: x * max(std, floor) + mean; x [..., D] (or [..., K, D])."""
    mean, scale = actions_lib.mean_scale(stats[key], stats.get("std_floor", actions_lib.STD_FLOOR))
    _check_width(x, mean, key)
    return x * scale + mean


def _check_width(x, mean: np.ndarray, key: str) -> None:
    if tuple(x.shape[x.ndim - mean.ndim:]) != mean.shape:
        raise ValueError(f"{key} has trailing shape {tuple(x.shape[x.ndim - mean.ndim:])} but "
                         f"the statistics have {mean.shape}; they come from a different "
                         f"dataset (or another chunk length)")
