"""The components' histories (:mod:`insgps_ros.graph.history`): runs read and trimmed as one sequence."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from insgps_ros.graph.history import RUN, History, Rows


def _pair(t: float, x: np.ndarray) -> tuple[float, float]:
    return t, float(x[0])


def _filled() -> tuple[History[tuple[float, float]], deque[tuple[float, float]]]:
    """A history of appended items and array runs, and the same items in a deque."""
    h: History[tuple[float, float]] = History()
    ref: deque[tuple[float, float]] = deque()
    t = 0.0
    for size in (3, 0, 1, RUN + 5, 7, 2):  # appended one by one (RUN + 5: over a run), then runs
        for _ in range(size):
            t += 1.0
            h.append(t, (t, -t))
            ref.append((t, -t))
        ts = [t + k + 1.0 for k in range(4)]
        h.extend(ts, Rows(_pair, ts, -np.array(ts)[:, None]))
        ref.extend((x, -x) for x in ts)
        t = ts[-1]
    return h, ref


def test_history_reads_as_its_items():
    h, ref = _filled()
    assert len(h) == len(ref) and list(h) == list(ref) and list(reversed(h)) == list(reversed(ref))
    assert [h[i] for i in range(-len(ref), len(ref))] == [ref[i] for i in range(-len(ref), len(ref))]
    assert list(h.stamps_newest_first()) == [t for t, _ in reversed(ref)]
    assert [h.stamp(i) for i in range(-len(ref), len(ref))] == [ref[i][0] for i in range(-len(ref), len(ref))]
    with pytest.raises(IndexError):
        h[len(ref)]


@pytest.mark.parametrize("cut", [0.5, 1.0, 2.5, 4.0, 5.0, 9.5, 200.0, 300.0, 1e9])
def test_trim_drops_what_is_older_inside_a_run_too(cut):
    h, ref = _filled()
    h.trim(cut)
    while ref and ref[0][0] < cut:
        ref.popleft()
    assert list(h) == list(ref) and list(reversed(h)) == list(reversed(ref)) and len(h) == len(ref)
    h.trim(cut + 0.5)  # again, from inside the first run
    while ref and ref[0][0] < cut + 0.5:
        ref.popleft()
    assert list(h) == list(ref) and (not ref or (h[0], h.stamp(0)) == (ref[0], ref[0][0]))


@pytest.mark.parametrize("k", [0, 1, 3, 4, 5, 30, RUN + 20])
def test_pop_newest_splits_runs_and_appends_after(k):
    h, ref = _filled()
    h.trim(2.5)
    while ref[0][0] < 2.5:
        ref.popleft()
    popped = h.pop_newest(k)
    assert popped == [ref.pop() for _ in range(k)][::-1]
    assert list(h) == list(ref) and len(h) == len(ref)
    t = ref[-1][0] + 1.0
    h.append(t, (t, 0.0))
    ref.append((t, 0.0))
    assert list(h) == list(ref) and h[-1] == (t, 0.0)
    h.clear()
    assert len(h) == 0 and list(h) == [] and not h


def test_rows_make_items_on_access_and_slice_lazily():
    made = []

    def make(t: float, x: np.ndarray) -> tuple[float, float]:
        made.append(t)
        return t, float(x[0])

    rows = Rows(make, [1.0, 2.0, 3.0], np.array([[4.0], [5.0], [6.0]]))
    tail = rows[1:]
    assert made == [] and len(tail) == 2
    assert tail[-1] == (3.0, 6.0) and list(rows) == [(1.0, 4.0), (2.0, 5.0), (3.0, 6.0)]
