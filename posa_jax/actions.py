"""The action codec: demo actions <-> the chunks the network predicts (``Codec``).

Two action modes (``config.model.action_mode``): ``joint`` (the 17-D action, executed as joint
targets) and ``ee`` (TCP position + top-down yaw + gripper, executed through IK); see ``Codec``.
Both the loader (``data.windows``) and the policy (``policies``) use the same ``Codec``.

Joint chunks relative to the observed state (``config.model.relative_actions``):

The 17-D action is ``[ee pos 3 | ee rot6d 6 | joint targets 7 | gripper 1]`` and the 17-D
state ``[joints 7 | finger opening 1 | ee pos 3 | ee rot6d 6]`` (``posa_jax.sim.env``). A demo's
next joint and end-effector targets sit within millimetres / hundredths of a radian of the
state they were commanded from, while their spread over a dataset is decimetres / tenths of a
radian: normalised absolute targets ask the network to copy the state precisely before it can
say anything about motion. Relative chunks (as openpi's delta-action transforms do)
subtract the state at the observation, ``reference(state_t)``, from every action of the chunk
t..t+H-1; the gripper stays absolute (an open/close command, not a position).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

ACTION_DIM = STATE_DIM = 17
# action dims with a state counterpart -> the state dim they are taken relative to
_ACTION_DIMS = np.arange(16)
_STATE_DIMS = np.concatenate([np.arange(8, 11), np.arange(11, 17), np.arange(0, 7)])
_SELECT = np.zeros((STATE_DIM, ACTION_DIM), np.float32)
_SELECT[_STATE_DIMS, _ACTION_DIMS] = 1.0


def reference(state):
    """state [..., 17] -> the action-layout reference [..., 17] (gripper entry 0)."""
    if state.shape[-1] != STATE_DIM:
        raise ValueError(f"state must have width {STATE_DIM}, got {state.shape}")
    return state @ _SELECT.astype(state.dtype)


def to_relative(actions, state):
    """actions [..., T, 17] (absolute), state [..., 17] at the chunk's first step -> relative."""
    return actions - reference(state)[..., None, :]


def to_absolute(actions, state):
    """Inverse of ``to_relative``."""
    return actions + reference(state)[..., None, :]


def relative_chunks(state: np.ndarray, action: np.ndarray, chunk: int) -> np.ndarray:
    """Every (t, k) pair of one episode as the loader builds it: action[min(t+k, T-1)] -
    reference(state[t]) for t < T, k < chunk -> [T * chunk, 17] (for statistics)."""
    state, action = np.asarray(state, np.float64), np.asarray(action, np.float64)
    n = len(action)
    idx = np.minimum(np.arange(n)[:, None] + np.arange(chunk)[None], n - 1)   # [T, H]
    return (action[idx] - reference(state)[:, None, :]).reshape(-1, action.shape[-1])


# ------------------------------------------------------------------------------ the codec
ACTION_MODES = ("joint", "ee")
EE_WIDTH = 5  # [dp 3 | dyaw 1 | gripper 1]
EE_STATS = "ee_action_steps"


def _xp(x):
    """numpy for numpy input, jax.numpy otherwise (the data pipeline never imports JAX)."""
    if isinstance(x, (np.ndarray, np.generic)):
        return np
    import jax.numpy as jnp
    return jnp


def wrap_angle(x):
    """Angles [...] -> the same rotation in [-pi, pi)."""
    xp = _xp(x)
    return xp.mod(x + np.pi, 2 * np.pi) - np.pi


def yaw_of_rot6d(r6):
    """[..., 6] (R00, R10, R20, R01, R11, R21) of a top-down hand -> its yaw [...] (the inverse
    of ``sim.expert.topdown_rot``: the closing axis is (-sin yaw, cos yaw, 0))."""
    xp = _xp(r6)
    return xp.arctan2(-r6[..., 1], -r6[..., 0])


def rot6d_of_yaw(yaw):
    """[...] -> rot6d [..., 6] of ``sim.expert.topdown_rot(yaw)``."""
    xp = _xp(yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    z = xp.zeros_like(c)
    return xp.stack([-c, -s, z, -s, c, z], -1)


def ee_command(action):
    """Absolute 17-D actions [..., 17] -> end-effector commands [..., 5]: (commanded TCP
    position 3, commanded top-down yaw 1, gripper 1)."""
    xp = _xp(action)
    return xp.concatenate([action[..., :3], yaw_of_rot6d(action[..., 3:9])[..., None],
                           action[..., 16:17]], -1)


def ee_reference(state):
    """state [..., 17] -> (TCP position [..., 3], TCP yaw [...]) that ee chunks are taken
    relative to."""
    return state[..., 8:11], yaw_of_rot6d(state[..., 11:17])


def ee_to_relative(command, state):
    """Commands [..., T, 5] and the state [..., 17] at the chunk's first step -> relative
    [..., T, 5]: position minus the TCP's, yaw minus the TCP's (wrapped to [-pi, pi)), gripper
    unchanged."""
    xp = _xp(command)
    pos, yaw = ee_reference(state)
    return xp.concatenate([command[..., :3] - pos[..., None, :],
                           wrap_angle(command[..., 3:4] - yaw[..., None, None]),
                           command[..., 4:5]], -1)


def ee_to_absolute(rel, state):
    """Inverse of ``ee_to_relative`` (the yaw comes back unwrapped around the TCP's)."""
    xp = _xp(rel)
    pos, yaw = ee_reference(state)
    return xp.concatenate([rel[..., :3] + pos[..., None, :], rel[..., 3:4] + yaw[..., None, None],
                           rel[..., 4:5]], -1)


def ee_relative_chunks(state: np.ndarray, action: np.ndarray, chunk: int) -> np.ndarray:
    """Every (t, k) pair of one episode as the loader builds it in ee mode -> [T, chunk, 5]."""
    state, action = np.asarray(state, np.float64), np.asarray(action, np.float64)
    n = len(action)
    idx = np.minimum(np.arange(n)[:, None] + np.arange(chunk)[None], n - 1)   # [T, H]
    return ee_to_relative(ee_command(action)[idx], state)


def action_mode(model_cfg) -> str:
    """``config.model.action_mode``, checked."""
    mode = str(model_cfg.action_mode)
    if mode not in ACTION_MODES:
        raise ValueError(f"config.model.action_mode={mode!r}; valid: {', '.join(ACTION_MODES)}")
    return mode


def chunk_width(model_cfg) -> int:
    """Width of the chunk the network predicts: 17 (joint) or 5 (ee)."""
    return EE_WIDTH if action_mode(model_cfg) == "ee" else int(model_cfg.action_dim)


# ------------------------------------------------------------ reading the statistics
# The dataset's statistics (``posa_jax.data.stats``, which computes them with this module's
# chunk functions) as the codec reads them: normalisation is (x - mean) / max(std, STD_FLOOR).
STD_FLOOR = 1e-3


def mean_scale(entry: Mapping[str, Any], std_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """(mean, max(std, std_floor)) of a statistics entry (``posa_jax.data.stats``), float32."""
    mean = np.asarray(entry["mean"], np.float32)
    scale = np.maximum(np.asarray(entry["std"], np.float32), np.float32(std_floor))
    return mean, scale


def require_relative(stats: Mapping[str, Any], where: str = "the dataset") -> None:
    """ValueError unless ``stats`` holds ``relative_action`` (model.relative_actions=True)."""
    if "relative_action" not in stats:
        raise ValueError(f"{where} has no 'relative_action' statistics (written by "
                         f"posa_jax.data.rlds.write_episodes since relative action chunks "
                         f"exist); re-generate the dataset, or train with "
                         f"--config.model.relative_actions=False")


def require_chunk_steps(stats: Mapping[str, Any], chunk: int,
                        where: str = "the dataset") -> None:
    """ValueError unless ``stats`` holds ``relative_action_steps`` for ``chunk`` offsets
    (``config.model.chunk_step_stats=True``)."""
    require_relative(stats, where)
    entry = stats.get("relative_action_steps")
    if entry is None:
        raise ValueError(f"{where} has no 'relative_action_steps' statistics (per chunk step; "
                         f"written by posa_jax.data.rlds.write_episodes since they exist); "
                         f"re-generate the dataset, or train with "
                         f"--config.model.chunk_step_stats=False")
    if len(entry["mean"]) != chunk:
        raise ValueError(f"{where}'s 'relative_action_steps' statistics cover chunks of "
                         f"{len(entry['mean'])} steps, the model's chunk is {chunk}; "
                         f"re-generate the statistics with chunk={chunk}")


class Codec:
    """One action codec for the loader and the policy: absolute commands <-> the network's
    normalised chunks.

    A *command* is what the controller executes: in ``joint`` mode the 17-D action (the env
    runs its joint targets), in ``ee`` mode [TCP position 3 | top-down yaw 1 | gripper 1],
    which ``policies.LearnedPolicy`` turns into joint targets by one damped-least-squares IK
    step from the state at execution time (the scripted expert's own controller).

    ``encode(command [..., T, W], state [..., 17])`` -> the normalised chunk; ``decode`` is its
    inverse, with the gripper thresholded at 0.5 (the demos' command is binary).
    - joint: absolute (``relative=False``, ``action`` statistics) or relative to
      ``reference(state)`` with one scale per dimension (``relative_action``) or per chunk
      step (``chunk_steps``: ``relative_action_steps``).
    - ee: always relative (``ee_to_relative``), normalised per chunk step (``ee_action_steps``):
      a target one step ahead spreads over millimetres, one 29 steps ahead over decimetres.
    """

    def __init__(self, mode: str, stats, chunk: int, relative: bool = False,
                 chunk_steps: bool = False, where: str = "the dataset"):
        if mode not in ACTION_MODES:
            raise ValueError(f"unknown action mode {mode!r}; valid: {', '.join(ACTION_MODES)}")
        self.mode, self.stats, self.chunk = mode, stats, int(chunk)
        if mode == "ee":
            self.key = EE_STATS
            entry = stats.get(EE_STATS)
            if entry is None:
                raise ValueError(f"{where} has no {EE_STATS!r} statistics (written with every "
                                 f"dataset since the ee action mode exists); re-generate the "
                                 f"dataset, or train with --config.model.action_mode=joint")
            if len(entry["mean"]) < self.chunk:
                raise ValueError(f"{where}'s {EE_STATS!r} statistics cover chunks of "
                                 f"{len(entry['mean'])} steps, the model's chunk is {chunk}")
            self.relative, self.chunk_steps = True, True
        else:
            self.relative, self.chunk_steps = bool(relative), bool(chunk_steps)
            if chunk_steps and not relative:
                raise ValueError("chunk_steps=True normalises relative chunks; it needs "
                                 "relative=True (config.model.relative_actions)")
            if chunk_steps:
                require_chunk_steps(stats, self.chunk, where)
            elif relative:
                require_relative(stats, where)
            self.key = ("relative_action_steps" if chunk_steps else "relative_action") \
                if relative else "action"
        # once, not per window: the loader encodes every training window with them
        self._mean, self._scale = mean_scale(
            stats[self.key], stats.get("std_floor", STD_FLOOR))

    @classmethod
    def for_model(cls, model_cfg, stats, where: str = "the dataset") -> "Codec":
        return cls(action_mode(model_cfg), stats, int(model_cfg.chunk),
                   bool(model_cfg.relative_actions), bool(model_cfg.chunk_step_stats), where)

    @property
    def width(self) -> int:
        return EE_WIDTH if self.mode == "ee" else ACTION_DIM

    def command_of(self, action):
        """Absolute 17-D demo actions [..., 17] -> commands [..., width]."""
        return ee_command(action) if self.mode == "ee" else action

    def _norm(self, x, inverse: bool):
        mean, scale = self._mean, self._scale
        if self.chunk_steps:
            mean, scale = mean[:x.shape[-2]], scale[:x.shape[-2]]
        if tuple(x.shape[-mean.ndim:]) != mean.shape:
            raise ValueError(f"{self.key} has shape {mean.shape}, the chunk {tuple(x.shape)}; "
                             "the statistics come from a different dataset or action mode")
        return x * scale + mean if inverse else (x - mean) / scale

    def encode(self, command, state):
        """Commands [..., T, width] (absolute) and the raw observed state [..., 17] -> the
        network's normalised chunk [..., T, width]."""
        if self.mode == "ee":
            rel = ee_to_relative(command, state)
        else:
            rel = to_relative(command, state) if self.relative else command
        return self._norm(rel, inverse=False)

    def decode(self, net, state):
        """Inverse of ``encode``, the gripper (last entry) thresholded at 0.5."""
        xp = _xp(net)
        raw = self._norm(net, inverse=True)
        if self.mode == "ee":
            raw = ee_to_absolute(raw, state)
        elif self.relative:
            raw = to_absolute(raw, state)
        grip = (raw[..., -1:] > 0.5).astype(raw.dtype)
        return xp.concatenate([raw[..., :-1], grip], axis=-1)
