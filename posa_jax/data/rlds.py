"""RLDS episodes on disk: a TFDS builder (array_record files) and a reader that needs no TensorFlow.

Layout written by ``write_episodes(episodes, data_dir, name)``::

    data_dir/name/VERSION/
        dataset_info.json  features.json          TFDS metadata
        name-train.array_record-00000-of-0000N    one record per episode
        name-val.array_record-...
        stats.json                                normalisation statistics (``posa_jax.data.stats``)
        episodes.json                             steps per episode per split (the window index)

The episode format (keys, dtypes, shapes) is described in ``posa_jax.data.episodes``.

Decisions: the split is by episode (a seeded permutation, largest-remainder counts, every split
with a positive fraction gets at least one episode); statistics come from the ``train`` split
only (all written episodes when there is no ``train`` split); an existing version is never
replaced unless ``overwrite=True``, and even then the new version is built in a temporary folder
and swapped in only once complete.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import tensorflow_datasets as tfds

from posa_jax.data import stats as stats_lib
from posa_jax.data.episodes import (EpisodeSpec, check_episode, features_for, from_rlds,
                                    spec_from_episode, to_rlds)

DEFAULT_NAME = "posa_sim_grasp"
DEFAULT_VERSION = "1.0.0"
STATS_FILE = "stats.json"
EPISODES_FILE = "episodes.json"
GENERATE_HINT = "run `python -m posa_jax.data.generate` (see its --help) to create one"


class PosaRLDSBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """RLDS episodes of the PosA sim; the name, version, shapes and episodes are arguments.

    ``split_episodes`` maps split name -> sequence of episode dicts (already checked); it is
    only read by ``download_and_prepare``. Reading goes through ``load_dataset`` instead.
    """

    # Nothing is downloaded. TFDS would otherwise look for a checksums file beside this module,
    # which needs the optional ``importlib_resources`` package for a builder inside a package.
    url_infos = None

    def __init__(self, *, name: str, version: str, spec: EpisodeSpec,
                 split_episodes: Mapping[str, Sequence[Mapping[str, Any]]], **kwargs):
        self.name = name  # TFDS reads the name and version from the instance before __init__.
        self.VERSION = tfds.core.Version(version)
        self.RELEASE_NOTES = {version: "PosA sim demos written by posa_jax.data.rlds"}
        self._spec = spec
        self._split_episodes = split_episodes
        super().__init__(file_format="array_record", **kwargs)

    def _info(self) -> tfds.core.DatasetInfo:
        h, w = self._spec.image_size
        return tfds.core.DatasetInfo(
            builder=self, features=features_for(self._spec), disable_shuffling=True,
            description=(f"PosA-VLA simulated grasp demos (RLDS): {self._spec.num_cameras} "
                         f"cameras {h}x{w}, state {self._spec.state_dim}, action "
                         f"{self._spec.action_dim}; written by posa_jax.data.rlds."))

    def _split_generators(self, dl_manager):
        del dl_manager
        return {split: self._generate_examples(eps) for split, eps in self._split_episodes.items()}

    def _generate_examples(self, episodes):
        for i in range(len(episodes)):
            yield i, to_rlds(episodes[i])


class _StagedEpisodes(Sequence):
    """Episodes spilled to ``.npz`` files (one pass over an iterable), read back lazily."""

    def __init__(self, folder: str, episodes: Iterable[Mapping[str, Any]]):
        self._files: list[str] = []
        self.spec: EpisodeSpec | None = None
        for i, episode in enumerate(episodes):
            self.spec = self.spec or spec_from_episode(episode)
            ep = check_episode(episode, self.spec, i)
            path = os.path.join(folder, f"{i:07d}.npz")
            text = {"language_instruction": ep.pop("language_instruction"),
                    "episode_metadata": ep.pop("episode_metadata")}
            np.savez(path, _json=np.frombuffer(json.dumps(text).encode(), np.uint8), **ep)
            self._files.append(path)

    def __len__(self) -> int:
        return len(self._files)

    def __getitem__(self, i):
        with np.load(self._files[i]) as z:
            ep = {k: z[k] for k in z.files if k != "_json"}
            ep.update(json.loads(z["_json"].tobytes().decode()))
        return ep


class _Checked(Sequence):
    """A sequence of episode dicts, checked against ``spec`` as they are read."""

    def __init__(self, episodes: Sequence[Mapping[str, Any]], spec: EpisodeSpec):
        self._episodes, self._spec = episodes, spec

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i):
        return check_episode(self._episodes[i], self._spec, i)


class _Subset(Sequence):
    def __init__(self, base: Sequence, indices: Sequence[int]):
        self._base, self._indices = base, list(indices)

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i):
        return self._base[self._indices[i]]


def assign_splits(num_episodes: int, splits: Mapping[str, float | Sequence[int]],
                  seed: int = 0) -> dict[str, list[int]]:
    """Split name -> sorted episode indices, by fractions (seeded permutation) or explicit lists.

    Fractions must be >= 0 and sum to 1; each split with a positive fraction gets at least one
    episode. Explicit lists must be disjoint and in range; unlisted episodes are not written.
    """
    if not splits:
        raise ValueError("splits is empty; pass e.g. {'train': 0.9, 'val': 0.1}")
    for name in splits:
        if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
            raise ValueError(f"split name {name!r} must be lower snake_case, e.g. 'train'")
    values = list(splits.values())
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        fracs = np.asarray(values, np.float64)
        if (fracs < 0).any() or abs(fracs.sum() - 1.0) > 1e-6:
            raise ValueError(f"split fractions {dict(splits)} must be >= 0 and sum to 1")
        positive = int((fracs > 0).sum())
        if num_episodes < positive:
            raise ValueError(f"{num_episodes} episode(s) cannot fill {positive} non-empty splits "
                             f"{dict(splits)}; write more episodes or use splits={{'train': 1.0}}")
        counts = np.floor(fracs * num_episodes).astype(np.int64)
        order = np.argsort(-(fracs * num_episodes - counts), kind="stable")
        counts[order[: num_episodes - counts.sum()]] += 1
        for k in np.flatnonzero((counts == 0) & (fracs > 0)):
            counts[np.argmax(counts)] -= 1
            counts[k] = 1
        perm = np.random.default_rng(seed).permutation(num_episodes)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        return {name: sorted(int(i) for i in perm[bounds[j]:bounds[j + 1]])
                for j, name in enumerate(splits)}
    if any(isinstance(v, (int, float)) for v in values):
        raise ValueError(f"splits {dict(splits)} mixes fractions and index lists; use one kind")
    out = {name: sorted(int(i) for i in idx) for name, idx in splits.items()}
    flat = [i for idx in out.values() for i in idx]
    if len(set(flat)) != len(flat):
        raise ValueError("explicit splits overlap: an episode index is listed in two splits")
    bad = [i for i in flat if not 0 <= i < num_episodes]
    if bad:
        raise ValueError(f"explicit split indices {bad[:5]} are outside 0..{num_episodes - 1}")
    empty = [name for name, idx in out.items() if not idx]
    if empty:
        raise ValueError(f"explicit splits {empty} are empty; drop them or give them episodes")
    return out


def check_writable(data_dir: str, name: str = DEFAULT_NAME, version: str = DEFAULT_VERSION,
                   overwrite: bool = False) -> str:
    """The version folder a write would create; ``FileExistsError`` if it exists and
    ``overwrite`` is False (callers check before spending minutes making episodes)."""
    final = os.path.join(data_dir, name, version)
    if os.path.exists(final) and not overwrite:
        raise FileExistsError(f"{final} already exists; pass another name or version, or "
                              f"overwrite=True to replace it")
    return final


def write_episodes(episodes: Sequence[Mapping[str, Any]] | Iterable[Mapping[str, Any]],
                   data_dir: str, name: str = DEFAULT_NAME,
                   splits: Mapping[str, float | Sequence[int]] | None = None, seed: int = 0,
                   version: str = DEFAULT_VERSION, overwrite: bool = False) -> str:
    """Writes episodes as an RLDS dataset plus ``stats.json``; returns the version folder.

    ``episodes``: a sequence (read by index, possibly twice) or any iterable (read once and
    spilled to a temporary folder under ``data_dir``). ``splits`` defaults to
    ``{'train': 0.9, 'val': 0.1}``. Raises ``FileExistsError`` if ``data_dir/name/version``
    exists and ``overwrite`` is False; nothing is changed in that case.
    """
    splits = {"train": 0.9, "val": 0.1} if splits is None else splits
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise ValueError(f"dataset name {name!r} must be lower snake_case (TFDS), e.g. "
                         f"{DEFAULT_NAME!r}")
    tfds.core.Version(version)  # raises ValueError on a malformed version
    final = check_writable(data_dir, name, version, overwrite)
    os.makedirs(data_dir, exist_ok=True)
    tmp_root = tempfile.mkdtemp(prefix=f".{name}-{version}-writing-", dir=data_dir)
    try:
        if isinstance(episodes, Sequence):
            if not len(episodes):
                raise ValueError("no episodes to write")
            spec = spec_from_episode(episodes[0])
            source: Sequence = _Checked(episodes, spec)
        else:
            staged = _StagedEpisodes(tmp_root, episodes)
            if staged.spec is None:
                raise ValueError("no episodes to write (the iterable was empty)")
            spec, source = staged.spec, staged
        assignment = assign_splits(len(source), splits, seed)
        split_eps = {s: _Subset(source, idx) for s, idx in assignment.items()}
        build_dir = os.path.join(tmp_root, "build")
        builder = PosaRLDSBuilder(name=name, version=version, spec=spec,
                                  split_episodes=split_eps, data_dir=build_dir)
        with _in_memory_shuffle():
            builder.download_and_prepare(
                download_dir=os.path.join(tmp_root, "downloads"),
                download_config=tfds.download.DownloadConfig(max_examples_per_split=None))
        built = os.path.join(build_dir, name, version)
        stat_split = "train" if "train" in split_eps else None
        stat_eps = split_eps[stat_split] if stat_split else source
        stats = stats_lib.compute_stats(stat_eps, split=stat_split or "all")
        stats_lib.save_stats(stats, os.path.join(built, STATS_FILE))
        lengths = {s: [int(eps[i]["action"].shape[0]) for i in range(len(eps))]
                   for s, eps in split_eps.items()}
        with open(os.path.join(built, EPISODES_FILE), "w") as f:
            json.dump({"episode_lengths": lengths, "source_index": assignment}, f)
        _swap_in(built, final, tmp_root)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return final


@contextlib.contextmanager
def _in_memory_shuffle():
    """TFDS's writer buffers a split in memory up to 1 GB and beyond that spills it to bucket
    files through ``tf.io.gfile``, i.e. TensorFlow, which the GPU machines lack. The episodes
    are in host memory already, so the buffer limit is lifted while a dataset is written."""
    from tensorflow_datasets.core import shuffle
    old = shuffle.MAX_MEM_BUFFER_SIZE
    shuffle.MAX_MEM_BUFFER_SIZE = max(old, 1 << 40)
    try:
        yield
    finally:
        shuffle.MAX_MEM_BUFFER_SIZE = old


def _swap_in(built: str, final: str, tmp_root: str) -> None:
    """Renames the finished ``built`` folder to ``final``; an old ``final`` is removed last."""
    os.makedirs(os.path.dirname(final), exist_ok=True)
    old = None
    if os.path.exists(final):
        old = os.path.join(tmp_root, f"replaced-{uuid.uuid4().hex}")
        os.rename(final, old)
    try:
        os.rename(built, final)
    except OSError:
        if old is not None:
            os.rename(old, final)
        raise


def available_datasets(data_dir: str) -> list[str]:
    """``name/version`` of every complete dataset under ``data_dir`` (sorted)."""
    found = []
    if os.path.isdir(data_dir):
        for name in sorted(os.listdir(data_dir)):
            folder = os.path.join(data_dir, name)
            if name.startswith(".") or not os.path.isdir(folder):
                continue
            for version in sorted(os.listdir(folder)):
                if os.path.isfile(os.path.join(folder, version, "dataset_info.json")):
                    found.append(f"{name}/{version}")
    return found


def dataset_path(data_dir: str, name: str = DEFAULT_NAME, version: str | None = None) -> str:
    """The version folder of ``name`` (newest complete version when ``version`` is None)."""
    present = available_datasets(data_dir)
    versions = [v.split("/", 1)[1] for v in present if v.split("/", 1)[0] == name]
    if version is not None:
        versions = [v for v in versions if v == version]
    if not versions:
        what = f"{name}" + (f" version {version}" if version else "")
        where = (f"it holds: {', '.join(present)}" if present else
                 f"it holds no datasets (entries: {sorted(os.listdir(data_dir))})"
                 if os.path.isdir(data_dir) else "that folder does not exist")
        raise FileNotFoundError(f"no dataset {what} in data dir {data_dir!r}; {where}. "
                                f"Point data_dir/name at an existing dataset or {GENERATE_HINT}")
    return os.path.join(data_dir, name, max(versions, key=tfds.core.Version))


class DatasetReadError(RuntimeError):
    """An episode of a written dataset cannot be read or decoded. The message names it and the
    fix; ``split``, ``episode``, ``file`` and ``why`` (the reader's error, one line) say the
    same for a report."""

    def __init__(self, message: str, split: str, episode: int, file: str, why: str):
        super().__init__(message)
        self.split, self.episode, self.file, self.why = split, episode, file, why


@dataclasses.dataclass
class EpisodeDataset:
    """One split of a written dataset, read through ``tfds.data_source`` (no TensorFlow).

    ``dataset[i]`` is episode i as the dict ``write_episodes`` took (arrays [T, ...], str,
    metadata dict); ``source[i]`` is the raw TFDS example (``steps`` a lazy sequence).
    """

    path: str
    split: str
    source: Any
    info: tfds.core.DatasetInfo
    episode_lengths: list[int]

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> dict:
        try:
            return from_rlds(self.source[int(i)])
        except Exception as err:  # array_record / TFDS decoding raise many kinds
            why = (str(err).strip().splitlines() or [""])[0][:200]
            why = f"{type(err).__name__}: {why}"
            raise DatasetReadError(self.read_error(int(i), why), self.split, int(i),
                                   self.shard_of(int(i)), why) from err

    def shard_of(self, i: int) -> str:
        """The file that holds episode i of this split ('?' if the metadata does not say)."""
        try:
            split = self.info.splits[self.split]
            ends = np.cumsum(split.shard_lengths)
            return os.path.join(self.path, split.filenames[int(np.searchsorted(ends, i,
                                                                                "right"))])
        except Exception:  # noqa: BLE001 (metadata of another TFDS version)
            return "?"

    def read_error(self, i: int, why: str) -> str:
        return (f"cannot read episode {i} of split {self.split!r} of {self.path} (file "
                f"{self.shard_of(i)}): {why}. List every bad episode with "
                f"`python -m posa_jax.data.check {os.path.dirname(os.path.dirname(self.path))}`, "
                "then regenerate the dataset (data.generate with overwrite) or train with "
                "--config.data.skip_bad_episodes=True")

    @property
    def stats(self) -> dict:
        return stats_lib.load_stats(os.path.join(self.path, STATS_FILE))

    def without(self, bad: Iterable[int]) -> "EpisodeSubset":
        """This split less the episodes ``bad`` (e.g. those ``data.check`` found damaged)."""
        bad = set(int(i) for i in bad)
        return EpisodeSubset(self, [i for i in range(len(self)) if i not in bad])


class EpisodeSubset(_Subset):
    """Some episodes of an ``EpisodeDataset``, with the same attributes the loader reads."""

    def __init__(self, base: EpisodeDataset, indices: Sequence[int]):
        super().__init__(base, indices)
        self.path, self.split, self.info = base.path, base.split, base.info
        self.episode_lengths = [base.episode_lengths[i] for i in self._indices]

    @property
    def stats(self) -> dict:
        return self._base.stats


def load_dataset(data_dir: str, name: str = DEFAULT_NAME, split: str = "train",
                 version: str | None = None) -> EpisodeDataset:
    """Opens one split for random access (array_record, no TensorFlow)."""
    path = dataset_path(data_dir, name, version)
    builder = tfds.builder_from_directory(path)
    if split not in builder.info.splits:
        raise ValueError(f"dataset {path} has no split {split!r}; it has "
                         f"{sorted(builder.info.splits)}")
    source = builder.as_data_source(split=split)
    index_file = os.path.join(path, EPISODES_FILE)
    lengths = None
    if os.path.isfile(index_file):
        with open(index_file) as f:
            lengths = json.load(f)["episode_lengths"].get(split)
    if lengths is None or len(lengths) != len(source):
        lengths = [len(source[i]["steps"]) for i in range(len(source))]
    return EpisodeDataset(path=path, split=split, source=source, info=builder.info,
                          episode_lengths=[int(n) for n in lengths])


def dataset_spec(info_or_dataset: tfds.core.DatasetInfo | EpisodeDataset) -> EpisodeSpec:
    """Image size, state/action width and camera count recorded in a dataset's features."""
    info = getattr(info_or_dataset, "info", info_or_dataset)
    steps = info.features["steps"]
    obs = steps["observation"]
    h, w, _ = obs["head_image"].shape
    return EpisodeSpec(image_size=(int(h), int(w)), state_dim=int(obs["state"].shape[0]),
                       action_dim=int(steps["action"].shape[0]),
                       num_cameras=int(obs["cam_K"].shape[0]))


def check_compatible(dataset_info: tfds.core.DatasetInfo | EpisodeDataset,
                     image_size: int | tuple[int, int], action_dim: int, num_cameras: int,
                     state_dim: int | None = None) -> EpisodeSpec:
    """Raises ``ValueError`` naming both values if the dataset does not fit the model config."""
    spec = dataset_spec(dataset_info)
    want = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
    problems = []
    if tuple(spec.image_size) != tuple(want):
        problems.append(f"image size: dataset {spec.image_size[0]}x{spec.image_size[1]}, "
                        f"config {want[0]}x{want[1]} (config.model.image_size)")
    if spec.action_dim != action_dim:
        problems.append(f"action width: dataset {spec.action_dim}, config {action_dim} "
                        f"(config.model.action_dim)")
    if spec.num_cameras != num_cameras:
        problems.append(f"cameras: dataset {spec.num_cameras}, config {num_cameras} "
                        f"(config.model.num_cameras)")
    if state_dim is not None and spec.state_dim != state_dim:
        problems.append(f"state width: dataset {spec.state_dim}, config {state_dim} "
                        f"(config.model.state_dim)")
    if problems:
        name = getattr(getattr(dataset_info, "info", dataset_info), "name", "dataset")
        raise ValueError(f"dataset {name} does not match the model config: "
                         + "; ".join(problems)
                         + ". Regenerate the data with matching settings or change the config.")
    return spec
