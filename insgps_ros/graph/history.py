"""Recent items in stamp order, kept a block at a time: the components' re-integration and fix histories.

The INS keeps its recent samples and states (re-integration after a
correction), the fusion its recent IMU samples and corrected states (late
fixes, levelling). The block paths add them a block at a time, as arrays; a
:class:`History` keeps such a block as one run and makes the item of one
sample only when a consumer reads it (:class:`Rows`), and drops the items
older than a stamp a run at a time (one bisection, not a call per sample).
The per-message paths append items one by one.
"""

from __future__ import annotations

from bisect import bisect_left
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Generic, TypeVar, overload

from numpy.typing import NDArray

T = TypeVar("T")

#: Items appended one by one go into runs of at most this many (a full run is dropped whole).
RUN = 256


class Rows(Sequence[T]):
    """Items made on access from rows of columns: item ``k`` is ``make(*(c[k] for c in columns))``.

    Parameters
    ----------
    make : callable
        Builds one item from one row of each column.
    columns : sequences of equal length
        Lists or arrays (row ``k`` of an array is a view).
    """

    __slots__ = ("_columns", "_make")

    def __init__(self, make: Callable[..., T], *columns: Sequence[Any] | NDArray) -> None:
        self._make = make
        self._columns = columns

    def __len__(self) -> int:
        return len(self._columns[0])

    def __iter__(self) -> Iterator[T]:
        return map(self._make, *self._columns)

    @overload
    def __getitem__(self, k: int) -> T: ...

    @overload
    def __getitem__(self, k: slice) -> Rows[T]: ...

    def __getitem__(self, k: int | slice) -> T | Rows[T]:
        if isinstance(k, slice):
            return Rows(self._make, *(c[k] for c in self._columns))
        return self._make(*[c[k] for c in self._columns])


class History(Generic[T]):
    """Items with strictly increasing stamps (s), held as runs: ``(stamps, items)`` pairs.

    Reads as a sequence of the items oldest first (``len``, ``h[i]``,
    iteration, ``reversed``); an item of a :class:`Rows` run is made on each
    access.
    """

    __slots__ = ("_first", "_n", "_open", "_runs")

    def __init__(self) -> None:
        self._runs: deque[tuple[list[float], Sequence[T]]] = deque()
        self._first = 0  # items of the oldest run before this index are dropped
        self._n = 0
        self._open = False  # the newest run is a list of this history's that append() fills

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> T:
        run, k = self._locate(i)
        return run[1][k]

    def stamp(self, i: int) -> float:
        """The stamp of item ``i`` (indexed as ``h[i]``), s, without making the item."""
        run, k = self._locate(i)
        return run[0][k]

    def _locate(self, i: int) -> tuple[tuple[list[float], Sequence[T]], int]:
        """The run that holds item ``i``, and the item's index in it."""
        if not -self._n <= i < self._n:
            raise IndexError(i)
        if i < 0:
            for run in reversed(self._runs):
                if -i <= len(run[0]):
                    return run, i
                i += len(run[0])
        i += self._first
        for run in self._runs:
            if i < len(run[0]):
                return run, i
            i -= len(run[0])
        raise IndexError(i)  # (unreachable: the count covers the runs)

    def __iter__(self) -> Iterator[T]:
        first = self._first
        for _, items in self._runs:
            for k in range(first, len(items)):
                yield items[k]
            first = 0

    def __reversed__(self) -> Iterator[T]:
        return self._newest_first(1)

    def stamps_newest_first(self) -> Iterator[float]:
        """The stamps, newest first, s (no item made)."""
        return self._newest_first(0)

    def _newest_first(self, column: int) -> Iterator[Any]:
        """Stamps (``column`` 0) or items (1), newest first (the consumers mostly stop after a few)."""
        runs = self._runs
        for j in range(len(runs) - 1, -1, -1):
            seq = runs[j][column]
            for k in range(len(seq) - 1, (self._first if j == 0 else 0) - 1, -1):
                yield seq[k]

    def append(self, t: float, item: T) -> None:
        """Add ``item`` stamped ``t`` (s, newer than every item held)."""
        if self._open:
            stamps, items = self._runs[-1]
            if len(stamps) < RUN:
                stamps.append(t)
                items.append(item)  # type: ignore[attr-defined]
                self._n += 1
                return
        self._runs.append(([t], [item]))
        self._open = True
        self._n += 1

    def extend(self, t: list[float], items: Sequence[T]) -> None:
        """Add the run ``items`` stamped ``t`` (s, increasing, newer than every item held), kept as given."""
        if t:
            self._runs.append((t, items))
            self._open = False
            self._n += len(t)

    def trim(self, t_min: float) -> None:
        """Drop the items stamped before ``t_min`` (s)."""
        runs = self._runs
        while runs and runs[0][0][-1] < t_min:
            self._n -= len(runs[0][0]) - self._first
            self._first = 0
            runs.popleft()
        if not runs:
            self._open = False
        elif (t := runs[0][0])[self._first] < t_min:
            first = bisect_left(t, t_min, self._first)
            self._n -= first - self._first
            self._first = first

    def pop_newest(self, k: int) -> list[T]:
        """Remove the ``k`` newest items; returns them oldest first."""
        out: list[T] = []
        runs = self._runs
        while k > 0:
            t, items = runs[-1]
            held = len(t) - (self._first if len(runs) == 1 else 0)
            if held <= k:
                runs.pop()
                out[:0] = items[len(t) - held :]
                if not runs:
                    self._first = 0
            else:
                runs[-1] = (t[: len(t) - k], items[: len(t) - k])
                out[:0] = items[len(t) - k :]
            self._n -= min(held, k)
            k -= held
        self._open = False
        return out

    def clear(self) -> None:
        """Drop every item."""
        self._runs.clear()
        self._first = self._n = 0
        self._open = False
