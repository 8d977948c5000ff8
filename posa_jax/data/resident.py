"""A training split resident on the device, its windows cut and batched by compiled code.

``pack`` decodes every episode of a split once (``windows.prepare_episode``) and lays it out as
flat step-major arrays (``Packed``; N steps, E episodes, C cameras)::

    images     uint8   [N, C, H, W, 3]    state     float32 [N, S] (normalised)
    actions    float32 [N, K, W]          the step's chunk, encoded on the host by the
                                          loader's own code (``windows.window_at``)
    ee_pos     float32 [N, 3]             hand_yaw  float32 [N]
    cam_K      float32 [N, C, 3, 3]       cam_pose  float32 [N, C, 4, 4]
    event      int32   [N]                flat index of the step's next gripper event, or -1
    episode    int32   [N]                the step's episode
    start      int32   [E]                length  int32 [E]: each episode's first flat index
                                          and its length
    grasp_pose float32 [E, 5]             tokens    int32 [E, L]

``ResidentLoader`` puts them on the device once and serves exactly the batches of
``windows.WindowLoader`` for the same seed, epoch, batch size and shuffle blocks (the same
``windows.epoch_order``; the chunks are the host's, bit for bit: XLA's arithmetic may differ
from numpy's in the last bit, so the codec runs once on the host at packing). Per
batch the host dispatches one compiled gather with one int32 scalar; the epoch's order (N
int32) goes to the device once per epoch. ``take(n)`` gathers the next n batches stacked, for
several train steps in one dispatch (``config.train.steps_per_dispatch``). Its position
(``state_dict``) is the host loader's, so a checkpoint resumes under either loader.

``choose_loader`` picks between the two (``config.data.loader``), from ``estimate_bytes``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from posa_jax import actions as actions_lib
from posa_jax.data import windows

LOADERS = ("auto", "host", "device")
_STEP_KEYS = ("images", "state", "actions", "ee_pos", "hand_yaw", "cam_K", "cam_pose")


@dataclass
class Packed:
    """A split as flat arrays (module docstring), on the host; ``lengths`` / ``offsets``
    [E] are each episode's length and first flat index."""
    arrays: dict[str, np.ndarray]
    lengths: np.ndarray
    offsets: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))


def estimate_bytes(lengths: Sequence[int], image_size: int, num_cameras: int,
                   state_dim: int, width: int, chunk: int = windows.CHUNK) -> int:
    """Device bytes of a packed split, from its episode lengths alone (nothing decoded): the
    per-step arrays (the module docstring), the per-episode ones ignored (they are small)."""
    steps = int(np.sum(lengths))
    floats = state_dim + chunk * width + 3 + 1 + num_cameras * (9 + 16)
    return steps * (num_cameras * image_size * image_size * 3 + 4 * floats + 4 * 2)


def episode_chunks(prep: Mapping[str, Any], chunk: int = windows.CHUNK) -> np.ndarray:
    """The encoded chunk of every step of a prepared episode, float32 [T, K, W]: exactly
    ``windows.window_at(prep, t)["actions"]`` for each t."""
    n = prep["command"].shape[0]
    idx = np.minimum(np.arange(n)[:, None] + np.arange(chunk)[None], n - 1)
    return np.stack([prep["codec"].encode(prep["command"][idx[t]], prep["state_raw"][t])
                     for t in range(n)]).astype(np.float32)


def pack(dataset, tokenizer: Callable[[Sequence[str]], np.ndarray],
         stats: Mapping[str, Any], codec: actions_lib.Codec, chunk: int = windows.CHUNK,
         progress: Callable[[int, int], None] | None = None) -> Packed:
    """Every episode of ``dataset`` (``len`` and ``dataset[i]``, as for ``WindowLoader``)
    prepared once and concatenated step-major; ``progress(done, total)`` after each one."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in _STEP_KEYS + (
        "event", "episode", "grasp_pose", "tokens")}
    lengths, offset = [], 0
    for i in range(len(dataset)):
        prep = windows.prepare_episode(dataset[i], stats, tokenizer, codec)
        n = int(prep["command"].shape[0])
        parts["images"].append(np.stack([prep["head_image"], prep["wrist_image"]], 1))
        parts["actions"].append(episode_chunks(prep, chunk))
        for k in _STEP_KEYS[3:] + ("state",):
            parts[k].append(np.asarray(prep[k]))
        ev = np.asarray(prep["event"], np.int64)
        parts["event"].append(np.where(ev >= 0, ev + offset, -1).astype(np.int32))
        parts["episode"].append(np.full((n,), i, np.int32))
        parts["grasp_pose"].append(np.asarray(prep["grasp_pose"], np.float32)[None])
        parts["tokens"].append(np.asarray(prep["tokens"], np.int32)[None])
        lengths.append(n)
        offset += n
        if progress is not None:
            progress(i + 1, len(dataset))
    if not lengths:
        raise ValueError("the split holds no episodes: nothing to put on the device")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    lengths = np.asarray(lengths, np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    arrays.update(start=offsets.astype(np.int32), length=lengths.astype(np.int32))
    return Packed(arrays, lengths, offsets)


def gather(arrays: Mapping[str, Any], flat, chunk: int = windows.CHUNK) -> dict:
    """Packed arrays (numpy or on the device) and flat step indices int [B] -> the batch of
    those windows, as ``windows.collate`` of ``windows.window_at`` builds it (jax.numpy:
    traceable)."""
    import jax.numpy as jnp

    a = arrays
    ep = a["episode"][flat]
    start, length = a["start"][ep], a["length"][ep]
    steps = (flat - start)[:, None] + jnp.arange(chunk)[None]             # [B, K]
    ev = a["event"][flat]
    valid = ev >= 0
    return {
        "images": a["images"][flat], "state": a["state"][flat], "actions": a["actions"][flat],
        "action_mask": steps < length[:, None], "tokens": a["tokens"][ep],
        "ee_pos": a["ee_pos"][flat],
        "task_point": jnp.where(valid[:, None], a["ee_pos"][jnp.maximum(ev, 0)], 0.0),
        "task_valid": valid, "grasp_pose": a["grasp_pose"][ep],
        "hand_yaw": a["hand_yaw"][flat], "cam_K": a["cam_K"][flat],
        "cam_pose": a["cam_pose"][flat]}


class ResidentLoader(windows.Position):
    """Batches of a ``Packed`` split gathered on the device (module docstring), with the
    interface ``posa_jax.train`` uses of ``windows.WindowLoader``: ``num_windows``, ``len``
    (batches per epoch, remainder dropped), ``state_dict`` / ``load_state_dict``
    (``windows.Position``: the host loader's format), ``iter`` (one iterator at a time, from
    the loader's position), ``close``. ``sharding``: where each batch goes (e.g. split over a
    ``data`` mesh axis); ``data_sharding``: where the packed arrays go (default: the first
    device; replicated over a mesh)."""

    def __init__(self, packed: Packed, batch_size: int, seed: int = 0, shuffle: bool = True,
                 block_episodes: int | None = 16, num_epochs: int | None = None,
                 sharding=None, data_sharding=None):
        import jax

        if batch_size < 1:
            raise ValueError(f"batch_size ({batch_size}) must be >= 1")
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.chunk = int(packed.arrays["actions"].shape[1])
        self.shuffle, self.block_episodes, self.num_epochs = bool(shuffle), block_episodes, \
            num_epochs
        self.episode_lengths = [int(n) for n in packed.lengths]
        self.num_windows = int(packed.lengths.sum())
        self.num_shards = 1
        if len(self) == 0:
            raise ValueError(f"{self.num_windows} windows make no batch of {batch_size}; "
                             "lower batch_size or write more episodes")
        self._offsets = np.asarray(packed.offsets, np.int64)
        self.arrays = jax.device_put(packed.arrays, data_sharding)
        b, k = self.batch_size, self.chunk
        self._gather = jax.jit(
            lambda arrays, order, at: gather(
                arrays, jax.lax.dynamic_slice(order, (at,), (b,)), k),
            out_shardings=sharding)
        stacked = jax.sharding.NamedSharding(
            sharding.mesh, jax.sharding.PartitionSpec(None, *sharding.spec)) \
            if isinstance(sharding, jax.sharding.NamedSharding) else None
        self._gather_stacked = jax.jit(
            lambda arrays, flat: jax.tree.map(
                lambda x: x.reshape(flat.shape + x.shape[1:]),
                gather(arrays, flat.reshape(-1), k)),
            out_shardings=stacked)
        self._epoch, self._index = 0, 0
        self._order: tuple[int, Any] | None = None
        self._host_order: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return self.num_windows // self.batch_size

    def _host_epoch_order(self, epoch: int) -> np.ndarray:
        """The flat step indices int32 [N] of one epoch's windows in reading order, on the host
        (kept for the epoch being read)."""
        if self._host_order is None or self._host_order[0] != epoch:
            eps, ts = windows.epoch_order(self.episode_lengths, epoch, self.seed, self.shuffle,
                                          self.block_episodes)
            self._host_order = (epoch, (self._offsets[eps] + ts).astype(np.int32))
        return self._host_order[1]

    def epoch_order(self, epoch: int):
        """``_host_epoch_order`` on the device (kept for the epoch being read)."""
        import jax

        if self._order is None or self._order[0] != epoch:
            self._order = (epoch, jax.device_put(self._host_epoch_order(epoch)))
        return self._order[1]

    def _roll_over(self) -> bool:
        """At an epoch's end (its remainder dropped), moves to the next epoch's start; whether
        it did."""
        if self._index < len(self) * self.batch_size:
            return False
        self._epoch, self._index = self._epoch + 1, 0
        return True

    def take(self, n: int) -> dict:
        """The next ``n`` batches of the iterator, stacked [n, B, ...] by one gather (their
        flat indices, n x B int32, go to the device), the position moved past them; an epoch
        ends and the next begins inside the n as the iterator's would."""
        rows = []
        for _ in range(int(n)):
            self._roll_over()
            at = self._index
            rows.append(self._host_epoch_order(self._epoch)[at:at + self.batch_size])
            self._index += self.batch_size
            self._roll_over()
        return self._gather_stacked(self.arrays, np.stack(rows))

    def _batches(self) -> Iterator[dict]:
        while self.num_epochs is None or self._epoch < self.num_epochs:
            if self._roll_over():
                continue
            order = self.epoch_order(self._epoch)
            batch = self._gather(self.arrays, order, np.int32(self._index))
            self._index += self.batch_size
            self._roll_over()
            yield batch

    def __iter__(self) -> Iterator[dict]:
        return self._batches()

    def close(self) -> None:
        self._order = self._host_order = None


def choose_loader(mode: str, need_bytes: int, budget_bytes: int, processes: int = 1
                  ) -> tuple[str, str]:
    """``config.data.loader`` -> ("host" | "device", why). ``budget_bytes`` <= 0: no device
    memory to size against (the CPU backend), so "auto" keeps the host loader. A forced
    "device" that cannot be served is a ValueError naming the fix."""
    if mode not in LOADERS:
        raise ValueError(f"config.data.loader={mode!r}; valid: {', '.join(LOADERS)}")
    gb = f"{need_bytes / 1e9:.2f} GB"
    if mode == "host":
        return "host", "config.data.loader='host'"
    if processes > 1:
        if mode == "device":
            raise ValueError("config.data.loader='device' serves one process; with "
                             f"{processes} processes use 'host' or 'auto'")
        return "host", f"{processes} processes: the device loader serves one"
    if mode == "device":
        if 0 < budget_bytes < need_bytes:
            raise ValueError(f"config.data.loader='device': the train split needs {gb}, over "
                             f"the device budget of {budget_bytes / 1e9:.2f} GB; set "
                             "config.data.loader='host' (or 'auto'), or raise "
                             "config.data.device_budget_gb")
        return "device", "config.data.loader='device'"
    if budget_bytes <= 0:
        return "host", ("no accelerator memory to size against (CPU backend); "
                        "--config.data.loader=device forces the device loader")
    if need_bytes > budget_bytes:
        return "host", (f"the train split needs {gb}, over the device budget of "
                        f"{budget_bytes / 1e9:.2f} GB (config.data.device_budget_gb)")
    return "device", f"the train split, {gb}, fits the budget of {budget_bytes / 1e9:.2f} GB"


def device_budget(budget_gb: float, fraction: float = 0.5) -> int:
    """Bytes the packed split may take: ``budget_gb`` when > 0, else ``fraction`` of the
    first device's memory where the backend reports it (GPU, TPU), else 0 (CPU)."""
    if budget_gb > 0:
        return int(budget_gb * 1e9)
    import jax

    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return 0
    stats = dev.memory_stats() or {}
    return int(fraction * stats.get("bytes_limit", 0))


__all__ = ["LOADERS", "Packed", "estimate_bytes", "pack", "gather", "ResidentLoader",
           "choose_loader", "device_budget"]
