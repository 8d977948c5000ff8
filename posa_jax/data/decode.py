"""Episode decoding for the window loader: in the calling thread, or ahead in worker processes.

Decoding one RLDS episode (reading its record and parsing the whole protobuf) is the loader's
main cost and holds the GIL, so threads do not help; processes do. ``ProcessDecoder`` keeps up
to ``ahead`` episodes decoding in a spawn-started process pool, in the order the loader will
first need them (``plan``). Results are the same as decoding in place, only earlier; the
loader's order and its position never depend on them.
"""

from __future__ import annotations

import collections
import multiprocessing
import os
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import numpy as np

_WORKER: dict[str, Any] = {}


def _open_in_worker(path: str, split: str) -> None:
    from posa_jax.data import rlds  # imported in the child process

    data_dir, name = os.path.split(os.path.dirname(path))
    _WORKER["dataset"] = rlds.load_dataset(data_dir, name, split, version=os.path.basename(path))


def _decode_in_worker(i: int) -> dict:
    return _WORKER["dataset"][i]


def first_use_order(episodes: np.ndarray) -> np.ndarray:
    """Episode ids int64 [N] -> the distinct ids in order of first appearance."""
    episodes = np.asarray(episodes, np.int64)
    _, first = np.unique(episodes, return_index=True)
    return episodes[np.sort(first)]


class InlineDecoder:
    """Decodes ``dataset[i]`` when asked."""

    def __init__(self, dataset):
        self._dataset = dataset

    def plan(self, order: Iterable[int], skip: Callable[[int], bool] = lambda i: False) -> None:
        del order, skip

    def discard(self, i: int) -> None:
        del i

    def get(self, i: int) -> dict:
        return self._dataset[i]

    def close(self) -> None:
        pass


class ProcessDecoder:
    """Decodes episodes of one written split in ``workers`` processes, ``ahead`` at a time."""

    def __init__(self, path: str, split: str, workers: int, ahead: int | None = None):
        if workers < 1:
            raise ValueError(f"decode workers must be >= 1, got {workers}")
        self._pool = ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"),
            initializer=_open_in_worker, initargs=(path, split))
        self._ahead = max(1, int(ahead if ahead is not None else 2 * workers))
        self._pending: collections.OrderedDict[int, Future] = collections.OrderedDict()
        self._order: Iterable[int] = iter(())
        self._skip: Callable[[int], bool] = lambda i: False

    def plan(self, order: Iterable[int], skip: Callable[[int], bool] = lambda i: False) -> None:
        """Episodes in the order they will be needed; ``skip(i)``: already decoded elsewhere."""
        for future in self._pending.values():
            future.cancel()
        self._pending.clear()
        self._order, self._skip = iter([int(i) for i in order]), skip
        self._top_up()

    def _top_up(self) -> None:
        while len(self._pending) < self._ahead:
            i = next(self._order, None)
            if i is None:
                return
            if i not in self._pending and not self._skip(i):
                self._pending[i] = self._pool.submit(_decode_in_worker, i)

    def discard(self, i: int) -> None:
        """Episode i was found elsewhere (a cache): drop its decode, make room for the next."""
        future = self._pending.pop(i, None)
        if future is not None:
            future.cancel()
            self._top_up()

    def get(self, i: int) -> dict:
        future = self._pending.pop(i, None)
        if future is None:  # not planned (or evicted and needed again): decode now
            future = self._pool.submit(_decode_in_worker, i)
        self._top_up()
        return future.result()

    def close(self) -> None:
        for future in self._pending.values():
            future.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
