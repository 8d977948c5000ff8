"""Action chunks relative to the observed state (``config.model.relative_actions``).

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
