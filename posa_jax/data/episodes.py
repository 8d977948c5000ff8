"""The episode format: shapes, validation, and the RLDS feature tree TFDS stores it with.

One episode (the dict ``posa_jax.data.generate`` yields, T steps, C = 2 cameras)::

    head_image, wrist_image  uint8   [T, H, W, 3]
    state                    float32 [T, S]        S = 17
    ee_pos                   float32 [T, 3]        world frame
    gripper_closed           bool    [T]
    cam_K                    float32 [T, C, 3, 3]
    cam_pose                 float32 [T, C, 4, 4]  world-from-camera
    action                   float32 [T, A]        A = 17
    reward                   float32 [T]
    discount                 float32 [T]           optional, 1.0 when absent
    is_first, is_last, is_terminal  bool [T]
    language_instruction     str
    episode_metadata         dict(object=str, condition=str, seed=int, grid_cell=int)

On disk it is RLDS: ``steps`` {observation {head_image, wrist_image, state, ee_pos,
gripper_closed, cam_K, cam_pose}, action, reward, discount, is_first, is_last, is_terminal,
language_instruction} and ``episode_metadata``. Images are ``Tensor(uint8)`` features (not
``Image``: PNG encoding would need TensorFlow), so writing and reading both run without it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

IMAGE_KEYS = ("head_image", "wrist_image")
OBS_KEYS = ("head_image", "wrist_image", "state", "ee_pos", "gripper_closed", "cam_K", "cam_pose")
STEP_KEYS = ("action", "reward", "discount", "is_first", "is_last", "is_terminal")
META_KEYS = {"object": str, "condition": str, "seed": int, "grid_cell": int}


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """Per-step shapes of one dataset; taken from the first episode written."""

    image_size: tuple[int, int]  # (H, W)
    state_dim: int
    action_dim: int
    num_cameras: int = 2

    def step_shapes(self) -> dict[str, tuple[tuple[int, ...], Any]]:
        """Key -> (per-step shape, dtype) of every array in an episode dict."""
        h, w = self.image_size
        c = self.num_cameras
        return {
            "head_image": ((h, w, 3), np.uint8), "wrist_image": ((h, w, 3), np.uint8),
            "state": ((self.state_dim,), np.float32), "ee_pos": ((3,), np.float32),
            "gripper_closed": ((), np.bool_), "cam_K": ((c, 3, 3), np.float32),
            "cam_pose": ((c, 4, 4), np.float32), "action": ((self.action_dim,), np.float32),
            "reward": ((), np.float32), "discount": ((), np.float32),
            "is_first": ((), np.bool_), "is_last": ((), np.bool_), "is_terminal": ((), np.bool_)}


def spec_from_episode(episode: Mapping[str, Any]) -> EpisodeSpec:
    """Reads image size, state/action widths and camera count from one episode dict."""
    for key in ("head_image", "state", "action", "cam_K"):
        if key not in episode:
            raise ValueError(f"episode has no {key!r} (keys: {sorted(episode)}); episodes must "
                             f"have the keys listed in posa_jax.data.rlds's docstring")
    img, state, action = (np.shape(episode[k]) for k in ("head_image", "state", "action"))
    if len(img) != 4 or len(state) != 2 or len(action) != 2:
        raise ValueError(f"expected head_image [T,H,W,3], state [T,S], action [T,A]; got "
                         f"{img}, {state}, {action}")
    return EpisodeSpec(image_size=(int(img[1]), int(img[2])), state_dim=int(state[1]),
                       action_dim=int(action[1]), num_cameras=int(np.shape(episode["cam_K"])[1]))


def check_episode(episode: Mapping[str, Any], spec: EpisodeSpec, index: int = 0) -> dict:
    """Validates one episode against ``spec``; returns it with arrays as exact-dtype numpy.

    Floats are cast to float32 and ints/bools checked, never silently reinterpreted: an image
    that is not uint8 is an error (a float image in [0, 1] would be stored as zeros).
    """
    where = f"episode {index}"
    out: dict[str, Any] = {}
    length = None
    for key, (shape, dtype) in spec.step_shapes().items():
        if key not in episode:
            if key == "discount":
                out[key] = None
                continue
            raise ValueError(f"{where} has no {key!r}; expected keys: {sorted(spec.step_shapes())}")
        arr = np.asarray(episode[key])
        if dtype == np.uint8 and arr.dtype != np.uint8:
            raise ValueError(f"{where}: {key} has dtype {arr.dtype}; images must be uint8 "
                             f"[T,H,W,3]")
        if dtype == np.bool_ and arr.dtype != np.bool_:
            raise ValueError(f"{where}: {key} has dtype {arr.dtype}; expected bool")
        if dtype == np.float32 and not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{where}: {key} has dtype {arr.dtype}; expected float32")
        if arr.shape[1:] != shape:
            raise ValueError(f"{where}: {key} has per-step shape {arr.shape[1:]} but the dataset "
                             f"(from the first episode) has {shape}; all episodes of one dataset "
                             f"must share image size, state/action width and camera count")
        if length is not None and arr.shape[0] != length:
            raise ValueError(f"{where}: {key} has {arr.shape[0]} steps, other keys have {length}")
        length = arr.shape[0]
        out[key] = arr.astype(dtype, copy=False)
    if not length:
        raise ValueError(f"{where} has no steps")
    if out["discount"] is None:
        out["discount"] = np.ones((length,), np.float32)
    text = episode.get("language_instruction")
    if not isinstance(text, str):
        raise ValueError(f"{where}: language_instruction must be a str, got {type(text).__name__}")
    out["language_instruction"] = text
    meta = episode.get("episode_metadata")
    if not isinstance(meta, Mapping) or set(meta) != set(META_KEYS):
        raise ValueError(f"{where}: episode_metadata must be a dict with exactly the keys "
                         f"{sorted(META_KEYS)}; got {meta!r}")
    out["episode_metadata"] = {k: t(meta[k]) for k, t in META_KEYS.items()}
    return out


def features_for(spec: EpisodeSpec) -> tfds.features.FeaturesDict:
    """The TFDS feature tree of an RLDS episode with ``spec``'s shapes."""
    f = tfds.features
    shapes = spec.step_shapes()

    def tensor(key: str):
        shape, dtype = shapes[key]
        if shape == ():
            return f.Scalar(dtype=dtype)
        # Raw bytes: a tf.Example int64/float list costs a Python loop per element to write
        # and a varint per pixel to read (measured: 5x slower to read, 2x larger for images).
        return f.Tensor(shape=shape, dtype=dtype, encoding=f.Encoding.BYTES)

    return f.FeaturesDict({
        "steps": f.Dataset({
            "observation": f.FeaturesDict({k: tensor(k) for k in OBS_KEYS}),
            **{k: tensor(k) for k in STEP_KEYS},
            "language_instruction": f.Text(),
        }),
        "episode_metadata": f.FeaturesDict({
            k: f.Text() if t is str else f.Scalar(dtype=np.int64) for k, t in META_KEYS.items()}),
    })


def to_rlds(ep: Mapping[str, Any]) -> dict:
    """A checked episode dict (``check_episode``) -> the nested RLDS example TFDS encodes."""
    length = ep["action"].shape[0]
    steps = [{"observation": {k: ep[k][t] for k in OBS_KEYS},
              **{k: ep[k][t] for k in STEP_KEYS},
              "language_instruction": ep["language_instruction"]} for t in range(length)]
    return {"steps": steps, "episode_metadata": dict(ep["episode_metadata"])}


def from_rlds(example: Mapping[str, Any]) -> dict:
    """A raw TFDS episode (nested, lazy ``steps``) -> arrays [T, ...] plus text and metadata."""
    steps = example["steps"]
    first = steps[0]
    rows = [first] + [steps[t] for t in range(1, len(steps))]
    ep = {k: np.stack([r["observation"][k] for r in rows]) for k in OBS_KEYS}
    ep.update({k: np.stack([r[k] for r in rows]) for k in STEP_KEYS})
    text = first["language_instruction"]
    ep["language_instruction"] = text.decode("utf-8") if isinstance(text, bytes) else str(text)
    meta = example["episode_metadata"]
    ep["episode_metadata"] = {
        k: (meta[k].decode("utf-8") if isinstance(meta[k], bytes) else t(meta[k]))
        for k, t in META_KEYS.items()}
    return ep
