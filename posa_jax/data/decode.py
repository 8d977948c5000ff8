"""Episode decoding for the window loader: in the producer thread, or ahead in a thread pool.

Decoding one RLDS episode (reading its array_record record, parsing the protobuf, stacking
the steps) is the loader's main cost once blocks do not fit in memory. ``ThreadDecoder`` keeps
up to ``ahead`` episodes decoding in threads, in the order the loader will first need them
(``plan``), so the C++ record read may overlap window assembly (not yet measured on the GPU
host: off by default). Results are the same as decoding in place, only earlier: the loader's
order and position never depend on them. (Worker processes were measured on the GPU host and
dropped: 2-8 of them gave no gain, moving a decoded episode back through a pipe costs about
as much as decoding it.)
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np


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


class ThreadDecoder:
    """Decodes ``dataset[i]`` in ``threads`` threads, up to ``ahead`` episodes before use."""

    def __init__(self, dataset, threads: int, ahead: int | None = None):
        if threads < 1:
            raise ValueError(f"decode threads must be >= 1, got {threads}")
        self._dataset = dataset
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="episode-decode")
        self._ahead = max(1, int(ahead if ahead is not None else 2 * threads))
        self._pending: collections.OrderedDict[int, Future] = collections.OrderedDict()
        self._order: Iterator[int] = iter(())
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
                self._pending[i] = self._pool.submit(self._dataset.__getitem__, i)

    def discard(self, i: int) -> None:
        """Episode i was found elsewhere (a cache): drop its decode, make room for the next."""
        future = self._pending.pop(i, None)
        if future is not None:
            future.cancel()
            self._top_up()

    def get(self, i: int) -> dict:
        future = self._pending.pop(i, None)
        if future is None:  # not planned (or evicted and needed again): decode now
            future = self._pool.submit(self._dataset.__getitem__, i)
        self._top_up()
        return future.result()

    def close(self) -> None:
        for future in self._pending.values():
            future.cancel()
        self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
