"""Bounded caches for what outlives one browser tab (runs, scenes, planners, drawables).

A debugger's server is shared by a team for a day: every α or margin typed, every scene
opened and every frame drawn adds an entry, so every cache that outlives a tab is bounded
by entries and by bytes, evicting the least recently used. An entry's bytes are those of the
numpy arrays it reaches (`nbytes`), which is where a run's or a drawable's memory is.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import gc
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

import numpy as np

V = TypeVar("V")

MB = 1 << 20


def nbytes(obj: object, _seen: set[int] | None = None, _depth: int = 0) -> int:
    """Bytes of the numpy arrays reachable from `obj` through dataclass fields, lists,
    tuples and dict values, each array counted once (a view counts as its own size)."""
    seen = set() if _seen is None else _seen
    if id(obj) in seen or _depth > 8:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return (
            int(obj.nbytes)
            if obj.dtype != object
            else sum(nbytes(x, seen, _depth + 1) for x in obj.ravel()[:10_000])
        )
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(nbytes(getattr(obj, f.name), seen, _depth + 1) for f in dataclasses.fields(obj))
    if isinstance(obj, (list, tuple)):
        return sum(nbytes(x, seen, _depth + 1) for x in obj)
    if isinstance(obj, dict):
        return sum(nbytes(x, seen, _depth + 1) for x in obj.values())
    return 0


class BoundedCache(Generic[V]):
    """A thread-safe least-recently-used mapping of at most `max_entries` entries and about
    `max_bytes` bytes (`size(value)`, `nbytes` by default). The newest entry is always kept,
    even alone over the byte budget, so the value just computed is never lost."""

    def __init__(
        self,
        max_entries: int,
        max_bytes: int,
        size: Callable[[object], int] = nbytes,
    ):
        if max_entries < 1 or max_bytes < 0:
            raise ValueError("a cache holds at least one entry and a non-negative budget")
        self.max_entries, self.max_bytes, self._size = int(max_entries), int(max_bytes), size
        self._items: OrderedDict[Hashable, tuple[V, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = self.evictions = 0

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            hit = self._items.get(key)
            if hit is None:
                self.misses += 1
                return None
            self._items.move_to_end(key)
            self.hits += 1
            return hit[0]

    def put(self, key: Hashable, value: V) -> V:
        size = int(self._size(value))
        with self._lock:
            old = self._items.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            self._items[key] = (value, size)
            self._bytes += size
            while len(self._items) > 1 and (
                len(self._items) > self.max_entries or self._bytes > self.max_bytes
            ):
                _, (_, s) = self._items.popitem(last=False)
                self._bytes -= s
                self.evictions += 1
        return value

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
            self._bytes = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items

    @property
    def bytes(self) -> int:
        return self._bytes

    def stats(self) -> str:
        return (
            f"{len(self)}/{self.max_entries} entries, {self._bytes / MB:.1f}/"
            f"{self.max_bytes / MB:.0f} MB, {self.hits} hits, {self.misses} misses, "
            f"{self.evictions} evicted"
        )


def _libc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "malloc_trim") and hasattr(libc, "mallopt") else None
    except OSError:  # not glibc (macOS, musl): nothing to hand back
        return None


_LIBC = _libc()
_M_ARENA_MAX = -8  # glibc's mallopt parameter


def few_heaps(n: int = 2) -> None:
    """Let glibc's malloc keep at most `n` heaps (arenas) for all threads. A server whose
    32-thread callback pool allocates and frees a tab's arrays on many threads otherwise
    spreads them over up to 8 heaps a core, each keeping its own freed pages; called before
    the server's threads start. A no-op where malloc is not glibc's."""
    if _LIBC is not None:
        _LIBC.mallopt(_M_ARENA_MAX, int(n))


def release_memory() -> None:
    """Collect reference cycles, then hand the heap pages they freed back to the system
    (glibc's `malloc_trim`; elsewhere only the collection). A closed tab's arrays were
    allocated on many threads' heaps and freed in pieces; glibc keeps such pages otherwise,
    so a server's resident memory would only grow."""
    gc.collect()
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
