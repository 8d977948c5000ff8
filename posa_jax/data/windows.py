"""Episodes -> training windows -> batches: a deterministic, resumable loader on numpy.

A window is one step t of one episode (C cameras, chunk K = 30, S = state width, A = action
width, L = tokenizer context)::

    images       uint8   [C, H, W, 3]  head then wrist, at step t
    state        float32 [S]           normalised (``posa_jax.data.stats.normalize``)
    actions      float32 [K, A]        the commands t .. t+K-1 through ``posa_jax.actions.Codec``
                                       (joint: A = 17, absolute or relative to the state at t,
                                       per-dim or per-step statistics; ee: A = 5, TCP position,
                                       yaw and gripper relative to the TCP at t, per-step
                                       statistics); past the episode's end the last command is
                                       repeated
    action_mask  bool    [K]           False on those repeated (padded) steps
    tokens       int32   [L]           the tokenized instruction
    ee_pos       float32 [3]           end-effector position at t, raw world frame
    task_point   float32 [3]           ee position at the next gripper event (zeros if none)
    task_valid   bool    []            whether there is a next gripper event
    grasp_pose   float32 [5]           the demo's grasp (``grasp_pose``): the oracle's
                                       privileged input (``config.model.oracle``) and
                                       the grasp head's target (``config.model.grasp_head``)
    hand_yaw     float32 []            the TCP's top-down yaw at t (the grasp head's target is
                                       the grasp yaw relative to it)
    cam_K        float32 [C, 3, 3]     intrinsics at t
    cam_pose     float32 [C, 4, 4]     world-from-camera at t

A batch stacks B windows on a leading axis. The next gripper event of step t is the first
frame t' >= t (t' >= 1) where ``gripper_closed[t'] != gripper_closed[t'-1]``; an event at t
itself counts.

Order. Every step of every episode is one window. With ``shuffle``, epoch e permutes the
episodes with ``default_rng([seed, e])``, cuts them into blocks of ``block_episodes`` and
permutes the windows inside each block (``block_episodes=None``: one block, a full shuffle).
Blocks bound memory: each episode is decoded once per epoch (decoding a whole RLDS episode is
the expensive part) and at most two blocks are held decoded. Batches never span epochs.
The position is (epoch, index of the next window in the epoch); ``state_dict`` returns it and
``load_state_dict`` resumes at exactly that window.
"""

from __future__ import annotations

import collections
import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from posa_jax import actions as actions_lib
from posa_jax.data import stats as stats_lib
from posa_jax.data.decode import InlineDecoder, ThreadDecoder, first_use_order

CHUNK = 30


def next_event_index(gripper_closed: np.ndarray) -> np.ndarray:
    """gripper_closed bool [T] -> int32 [T]: index of the next gripper event >= t, or -1."""
    g = np.asarray(gripper_closed, np.bool_)
    length = g.shape[0]
    is_event = np.zeros((length,), np.bool_)
    is_event[1:] = g[1:] != g[:-1]
    frames = np.where(is_event, np.arange(length), length)
    nxt = np.minimum.accumulate(frames[::-1])[::-1]
    return np.where(nxt < length, nxt, -1).astype(np.int32)


def chunk_indices(t: int, length: int, chunk: int = CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Steps int64 [chunk] of the action chunk at t (clamped to length-1), and mask [chunk]."""
    steps = t + np.arange(chunk)
    return np.minimum(steps, length - 1), steps < length


def first_close_index(gripper_closed: np.ndarray) -> int:
    """The first frame where the gripper closes (its grasp), or the last frame if it never
    does."""
    g = np.asarray(gripper_closed, np.bool_)
    hits = np.flatnonzero(g[1:] & ~g[:-1]) + 1
    return int(hits[0]) if hits.size else len(g) - 1


def grasp_pose(ee_pos: np.ndarray, action: np.ndarray, gripper_closed: np.ndarray) -> np.ndarray:
    """The demo's grasp [5]: the TCP position at its first close and (cos 2y, sin 2y) of the
    yaw it commanded there (doubled: a parallel-jaw grasp is the same turned by pi)."""
    c = first_close_index(gripper_closed)
    yaw = actions_lib.yaw_of_rot6d(np.asarray(action[c, 3:9], np.float64))
    return np.concatenate([ee_pos[c], [np.cos(2 * yaw), np.sin(2 * yaw)]]).astype(np.float32)


def prepare_episode(ep: Mapping[str, Any], stats: Mapping[str, Any],
                    tokenizer: Callable[[Sequence[str]], np.ndarray],
                    codec: actions_lib.Codec | None = None, relative: bool = False,
                    chunk_steps: bool = False) -> dict[str, Any]:
    """An episode dict (arrays [T, ...]) -> what windows are cut from: the codec's commands
    (raw), the raw state the chunk is taken relative to, the normalised state and the rest.
    ``codec`` default: joint actions, ``relative`` / ``chunk_steps`` as the loader's."""
    codec = codec or actions_lib.Codec("joint", stats, CHUNK, relative, chunk_steps)
    ee_pos = np.asarray(ep["ee_pos"], np.float32)
    tokens = np.asarray(tokenizer([ep["language_instruction"]]))
    if tokens.ndim != 2 or tokens.shape[0] != 1:
        raise ValueError(f"tokenizer must map a list of 1 text to [1, L]; got {tokens.shape}")
    state = np.asarray(ep["state"], np.float32)
    action = np.asarray(ep["action"], np.float32)
    return {
        "codec": codec, "command": codec.command_of(action).astype(np.float32),
        "state_raw": state,
        "head_image": np.asarray(ep["head_image"], np.uint8),
        "wrist_image": np.asarray(ep["wrist_image"], np.uint8),
        "state": stats_lib.normalize(state, stats, "state"),
        "ee_pos": ee_pos, "event": next_event_index(ep["gripper_closed"]),
        "grasp_pose": grasp_pose(ee_pos, action, ep["gripper_closed"]),
        "hand_yaw": actions_lib.ee_reference(np.asarray(state, np.float64))[1].astype(
            np.float32),
        "cam_K": np.asarray(ep["cam_K"], np.float32),
        "cam_pose": np.asarray(ep["cam_pose"], np.float32),
        "tokens": tokens[0].astype(np.int32)}


def window_at(prep: Mapping[str, Any], t: int, chunk: int = CHUNK) -> dict[str, np.ndarray]:
    """One training window at step t of a prepared episode (keys: module docstring)."""
    length = prep["command"].shape[0]
    if not 0 <= t < length:
        raise ValueError(f"step {t} is outside the episode's 0..{length - 1}")
    idx, mask = chunk_indices(t, length, chunk)
    event = int(prep["event"][t])
    valid = event >= 0
    acts = prep["codec"].encode(prep["command"][idx], prep["state_raw"][t]).astype(np.float32)
    return {
        "images": np.stack([prep["head_image"][t], prep["wrist_image"][t]]),
        "state": prep["state"][t],
        "actions": acts,
        "action_mask": mask,
        "tokens": prep["tokens"],
        "ee_pos": prep["ee_pos"][t],
        "task_point": prep["ee_pos"][event] if valid else np.zeros((3,), np.float32),
        "task_valid": np.bool_(valid),
        "grasp_pose": prep["grasp_pose"],
        "hand_yaw": prep["hand_yaw"][t],
        "cam_K": prep["cam_K"][t],
        "cam_pose": prep["cam_pose"][t]}


def epoch_order(lengths: Sequence[int], epoch: int, seed: int, shuffle: bool,
                block_episodes: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(episode int64 [N], step int64 [N]) of every window of one epoch, in reading order."""
    lengths = np.asarray(lengths, np.int64)
    num = lengths.shape[0]
    rng = np.random.default_rng([seed, epoch])
    episodes = rng.permutation(num) if shuffle else np.arange(num)
    block = num if block_episodes is None else max(1, int(block_episodes))
    ep_parts, t_parts = [], []
    for start in range(0, num, block):
        ids = episodes[start:start + block]
        ep = np.repeat(ids, lengths[ids])
        t = np.concatenate([np.arange(n) for n in lengths[ids]])
        if shuffle:
            perm = rng.permutation(ep.shape[0])
            ep, t = ep[perm], t[perm]
        ep_parts.append(ep)
        t_parts.append(t)
    return np.concatenate(ep_parts), np.concatenate(t_parts)


def collate(samples: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stacks windows on a new leading axis B."""
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


class Position:
    """A loader's position in its epochs and its checkpoint format, shared by every loader
    (this module's and ``data.resident``'s), so a checkpoint resumes under either. Needs the
    attributes ``_epoch``, ``_index``, ``seed``, ``batch_size``, ``num_shards`` and
    ``num_windows``."""

    def state_dict(self) -> dict[str, int]:
        """The position after the last batch taken: {'epoch', 'index', ...checks}."""
        return {"epoch": self._epoch, "index": self._index, "seed": self.seed,
                "batch_size": self.batch_size, "num_shards": self.num_shards,
                "num_windows": self.num_windows}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Resumes at ``state`` (from ``state_dict``); call before ``iter``."""
        for key in ("seed", "batch_size", "num_shards", "num_windows"):
            if key in state and int(state[key]) != getattr(self, key):
                raise ValueError(f"loader state has {key}={state[key]} but this loader has "
                                 f"{getattr(self, key)}; resume with the same dataset and config")
        epoch, index = int(state["epoch"]), int(state["index"])
        if epoch < 0 or not 0 <= index <= self.num_windows:
            raise ValueError(f"loader state epoch={epoch} index={index} is out of range")
        self._epoch, self._index = epoch, index


class WindowLoader(Position):
    """Iterable of numpy batches of windows; deterministic given ``seed``; resumable.

    ``dataset``: anything with ``len`` and ``dataset[i]`` -> episode dict (an
    ``rlds.EpisodeDataset``, or a list of episode dicts); its ``episode_lengths`` attribute is
    used when present. ``stats``: the dataset's normalisation statistics. ``prefetch``: batches
    a background thread builds ahead (0: build in the caller's thread). ``decode_threads``:
    threads that decode episodes ahead of use (0: decode in the producer thread); the batches
    are the same either way. ``block_episodes``: see the module docstring (None: all episodes
    stay decoded in memory, a full shuffle). ``num_epochs``: None iterates forever.
    ``relative``: action chunks relative to the state at t (``config.model.relative_actions``);
    ``chunk_steps``: normalised per chunk step (``config.model.chunk_step_stats``);
    ``action_mode``: "joint" or "ee" (``posa_jax.actions.Codec``: what a chunk holds).
    ``num_shards``/``shard_index`` (multi-host: ``jax.process_count()``/``process_index()``):
    every host walks the same global order in global batches of ``batch_size * num_shards``
    and takes its own ``batch_size`` slice, so the position (and a checkpoint) is the same on
    every host.
    ``iter(loader)`` starts at the loader's position and advances it as batches are taken;
    one iterator at a time (a new ``iter`` closes the previous one). ``close()`` stops threads.
    """

    def __init__(self, dataset, tokenizer: Callable[[Sequence[str]], np.ndarray],
                 stats: Mapping[str, Any], batch_size: int, chunk: int = CHUNK, seed: int = 0,
                 shuffle: bool = True, drop_remainder: bool = True,
                 block_episodes: int | None = 16, prefetch: int = 2,
                 num_epochs: int | None = None, decode_threads: int = 0,
                 num_shards: int = 1, shard_index: int = 0, relative: bool = False,
                 chunk_steps: bool = False, action_mode: str = "joint"):
        if batch_size < 1 or chunk < 1:
            raise ValueError(f"batch_size ({batch_size}) and chunk ({chunk}) must be >= 1")
        if not 0 <= shard_index < num_shards:
            raise ValueError(f"shard_index {shard_index} must be in 0..num_shards-1 "
                             f"(num_shards={num_shards}); pass jax.process_index(), "
                             f"jax.process_count()")
        if num_shards > 1 and not drop_remainder:
            raise ValueError("num_shards > 1 needs drop_remainder=True (every host must get "
                             "a full batch)")
        self.num_shards, self.shard_index = int(num_shards), int(shard_index)
        stats_lib.validate_stats(stats)
        self.codec = actions_lib.Codec(action_mode, stats, int(chunk), relative, chunk_steps)
        self.relative, self.chunk_steps = self.codec.relative, self.codec.chunk_steps
        self.dataset, self.tokenizer, self.stats = dataset, tokenizer, stats
        self.batch_size, self.chunk, self.seed = int(batch_size), int(chunk), int(seed)
        self.shuffle, self.drop_remainder = bool(shuffle), bool(drop_remainder)
        self.block_episodes, self.prefetch, self.num_epochs = block_episodes, prefetch, num_epochs
        lengths = getattr(dataset, "episode_lengths", None)
        if lengths is None:
            lengths = [len(dataset[i]["action"]) for i in range(len(dataset))]
        self.episode_lengths = [int(n) for n in lengths]
        self.num_windows = int(sum(self.episode_lengths))
        if len(self) == 0:
            raise ValueError(f"{self.num_windows} windows make no batch of {batch_size} with "
                             f"drop_remainder=True; lower batch_size or write more episodes")
        self._epoch, self._index = 0, 0
        self._active: LoaderIterator | None = None
        self._cache: collections.OrderedDict[int, dict] = collections.OrderedDict()
        num = len(self.episode_lengths)
        self._cache_size = num if block_episodes is None else min(num, 2 * max(1, block_episodes))
        self.decode_threads = int(decode_threads)
        self._decoder: InlineDecoder | ThreadDecoder | None = None

    def __len__(self) -> int:
        """Batches per epoch."""
        full, rest = divmod(self.num_windows, self.batch_size * self.num_shards)
        return full + (0 if self.drop_remainder or not rest else 1)

    def _episode(self, i: int) -> dict:
        prep = self._cache.get(i)
        if prep is None:
            prep = prepare_episode(self._decoder.get(i), self.stats, self.tokenizer,
                                   self.codec)
            self._cache[i] = prep
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(i)
            self._decoder.discard(i)
        return prep

    def _batches(self, epoch: int, index: int) -> Iterator[tuple[dict, tuple[int, int]]]:
        """(batch, position after it) from (epoch, index) on."""
        while self.num_epochs is None or epoch < self.num_epochs:
            eps, ts = epoch_order(self.episode_lengths, epoch, self.seed, self.shuffle,
                                  self.block_episodes)
            step = self.batch_size * self.num_shards  # one global batch, all hosts
            end = len(self) * step if self.drop_remainder else self.num_windows
            self._decoder.plan(first_use_order(eps[index:end]), skip=self._cache.__contains__)
            for start in range(index, end, step):
                stop = min(start + step, end)
                mine = slice(start + self.shard_index * self.batch_size,
                             min(start + (self.shard_index + 1) * self.batch_size, stop))
                samples = [window_at(self._episode(int(e)), int(t), self.chunk)
                           for e, t in zip(eps[mine], ts[mine])]
                yield collate(samples), ((epoch, stop) if stop < end else (epoch + 1, 0))
            epoch, index = epoch + 1, 0

    def __iter__(self) -> "LoaderIterator":
        """A fresh iterator from the current position; an earlier one is closed first."""
        if self._active is not None:
            self._active.close()
        if self._decoder is None:
            self._decoder = (ThreadDecoder(self.dataset, self.decode_threads)
                             if self.decode_threads else InlineDecoder(self.dataset))
        self._active = LoaderIterator(self, self._batches(self._epoch, self._index),
                                      self.prefetch)
        return self._active

    def close(self) -> None:
        """Stops the active iterator's thread and the decode processes (if any)."""
        if self._active is not None:
            self._active.close()
            self._active = None
        if self._decoder is not None:
            self._decoder.close()
            self._decoder = None


_END = object()


def _fill(batches: Iterator, out: queue.Queue, stop: threading.Event) -> None:
    """Producer thread: moves ``batches`` into ``out`` until exhausted or ``stop`` is set."""

    def put(item) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    try:
        for item in batches:
            if not put(item):
                return
        put(_END)
    except BaseException as err:  # handed to the consumer, raised there
        put(err)


class LoaderIterator:
    """Iterator over a ``WindowLoader``'s batches, optionally built ahead by a thread."""

    def __init__(self, loader: WindowLoader, batches: Iterator, prefetch: int):
        self._loader, self._batches = loader, batches
        self._queue: queue.Queue | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if prefetch > 0:
            self._queue = queue.Queue(maxsize=prefetch)
            self._thread = threading.Thread(target=_fill, args=(batches, self._queue, self._stop),
                                            daemon=True, name="WindowLoader-prefetch")
            self._thread.start()

    def __iter__(self) -> "LoaderIterator":
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._stop.is_set():
            raise StopIteration
        if self._queue is None:
            item = next(self._batches)
        else:
            item = self._queue.get()
            if item is _END:
                self.close()
                raise StopIteration
            if isinstance(item, BaseException):
                self.close()
                raise item
        batch, (epoch, index) = item
        self._loader._epoch, self._loader._index = epoch, index
        return batch

    def state_dict(self) -> dict[str, int]:
        """The loader's position after the last batch this iterator returned."""
        return self._loader.state_dict()

    def close(self) -> None:
        """Stops the background thread (batches built ahead are dropped, not counted)."""
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():
                try:
                    self._queue.get(timeout=0.05)
                except queue.Empty:
                    pass
            self._thread.join()

    def __del__(self):
        self._stop.set()


class DeviceIterator:
    """Puts batches on devices ``size`` ahead; ``state_dict`` matches the batch last returned."""

    def __init__(self, iterator: Iterator, size: int = 2, sharding=None):
        import jax  # local: the data pipeline itself needs no JAX

        self._jax, self._it, self._sharding = jax, iterator, sharding
        self._size = max(1, int(size))
        self._queue: collections.deque = collections.deque()
        self._state = self._source_state()
        self._fill()

    def _source_state(self):
        fn = getattr(self._it, "state_dict", None)
        return fn() if fn is not None else None

    def _fill(self) -> None:
        while len(self._queue) < self._size:
            try:
                batch = next(self._it)
            except StopIteration:
                return
            put = self._jax.device_put(batch, self._sharding)
            self._queue.append((put, self._source_state()))

    def __iter__(self) -> "DeviceIterator":
        return self

    def __next__(self):
        if not self._queue:
            raise StopIteration
        batch, self._state = self._queue.popleft()
        self._fill()
        return batch

    def state_dict(self) -> dict[str, int] | None:
        """Position of the source after the batch last returned (None if it has none)."""
        return None if self._state is None else dict(self._state)


def prefetch_to_device(iterator: Iterator, size: int = 2, sharding=None) -> DeviceIterator:
    """Wraps an iterator of numpy pytrees: ``jax.device_put`` each ``size`` batches ahead.

    ``sharding``: an optional ``jax.sharding.Sharding`` applied to every leaf, e.g.
    ``NamedSharding(mesh, PartitionSpec('data'))`` to split the batch axis for data parallel
    (B must divide by the mesh's data size). Save ``state_dict()`` of the returned iterator,
    not the loader's: the loader runs ``size`` batches ahead of what the step has seen.
    """
    return DeviceIterator(iterator, size, sharding)


__all__ = ["CHUNK", "next_event_index", "chunk_indices", "prepare_episode", "window_at",
           "epoch_order", "collate", "Position", "WindowLoader", "LoaderIterator", "DeviceIterator",
           "prefetch_to_device"]
