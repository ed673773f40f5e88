"""Replay many bags at once: one task per bag, a combined progress line, a summary table.

``insgps replay BAG... --out-dir DIR -j N`` runs :func:`replay_many` on this
machine: each bag is replayed by :func:`replay_one`
(:func:`insgps_ros.replay.replay_bag` with the errors caught) in a worker
process of a :class:`~concurrent.futures.ProcessPoolExecutor`.
``--scheduler tcp://HOST:8786`` sends the same tasks to a Dask distributed
cluster instead (:func:`replay_many` with ``scheduler=``): one task per bag,
progress through a ``distributed.Queue``, the same summary. A bag that fails
is reported in its row either way and does not stop the others.

:func:`replay_one` is self-contained (paths in, a picklable
:class:`BagResult` out). On a cluster the bags and the output directory must
be on storage every worker sees at the same path, and the workers need the
package installed (``pip install -e .`` and ``requirements-cluster.txt``).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import queue
import signal
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from insgps_ros.progress import format_duration

__all__ = [
    "BAG_PARAMS",
    "BagResult",
    "BatchProgress",
    "ClusterError",
    "format_table",
    "output_paths",
    "replay_many",
    "replay_one",
    "write_summary",
]

#: Parameter file ``insgps simulate`` writes into a bag; used per bag with ``params=BAG_PARAMS``.
BAG_PARAMS = "insgps_params.yaml"


class ClusterError(Exception):
    """The Dask cluster cannot be used (dask.distributed not installed, scheduler unreachable)."""


@dataclass
class BagResult:
    """Outcome of the replay of one bag (picklable; ``asdict`` gives its JSON form).

    Attributes
    ----------
    bag, out : str
        Input and output bag paths.
    status : str
        ``ok``, ``interrupted``, ``error`` or ``cancelled`` (never started).
    error : str
        One-line reason when ``status`` is ``error``.
    imu_samples, fixes : int
        IMU samples and GNSS fixes read.
    fused : int
        GNSS fixes fused (accepted by the filter's gate).
    duration : float
        Time span of the bag, s.
    wall_time : float
        Wall time of the replay, s.
    odometry : int
        ``/odometry/filtered`` messages written.
    warnings : list of str
        Warnings of the replay.
    """

    bag: str
    out: str
    status: str = "ok"
    error: str = ""
    imu_samples: int = 0
    fixes: int = 0
    fused: int = 0
    duration: float = 0.0
    wall_time: float = 0.0
    odometry: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def realtime_factor(self) -> float:
        """Bag duration over wall time (how many times faster than real time); NaN if unknown."""
        return self.duration / self.wall_time if self.wall_time > 0.0 and self.duration > 0.0 else math.nan

    @property
    def samples_per_second(self) -> float:
        """IMU samples per second of wall time."""
        return self.imu_samples / self.wall_time if self.wall_time > 0.0 else math.nan


def _one_line(text: object, limit: int = 200) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _bag_span(bag: Path) -> float:
    """Time span of a bag from its metadata, s (0 if it cannot be read)."""
    from insgps_ros.bag import BagError, BagReader

    try:
        with BagReader(bag) as r:
            return max(r.end_ns - r.start_ns, 0) / 1e9
    except BagError:
        return 0.0


def replay_one(
    bag: str | Path,
    out: str | Path,
    params: str | Path | None = None,
    latency: float = 0.0,
    drop_every: int = 0,
    compress: bool = False,
    progress: Callable[[float], None] | None = None,
    smooth: bool = False,
) -> BagResult:
    """Replay one bag with :func:`insgps_ros.replay.replay_bag`; errors are reported, not raised.

    Parameters
    ----------
    bag, out : str or Path
        Input bag and output bag directory (must not exist).
    params : str or Path, optional
        ROS 2 parameter file; :data:`BAG_PARAMS` (``"insgps_params.yaml"``)
        means the file of that name inside the bag directory, if there is one.
    latency, drop_every : float, int
        Transport of the corrections (:class:`insgps_ros.replay.Loop`).
    compress : bool
        zstd-compress the output.
    progress : callable, optional
        Called with the fraction of the bag done.
    smooth : bool
        Also run the smoother (``replay_bag(..., smooth=True)``).

    Returns
    -------
    BagResult
        ``status`` is ``error`` with a one-line ``error`` for anything that
        went wrong (unreadable bag, bad parameters, a bug).
    """
    from insgps_ros.bag import BagError
    from insgps_ros.graph.params import ParameterError
    from insgps_ros.replay import Loop, replay_bag

    bag, out = Path(bag), Path(out)
    result = BagResult(str(bag), str(out))
    if params is not None and str(params) == BAG_PARAMS:
        own = bag / BAG_PARAMS
        params = own if own.is_file() else None
    t0 = time.perf_counter()
    try:
        extra = {"smooth": True} if smooth else {}
        summary = replay_bag(
            bag, out, params, Loop(latency, drop_every), progress, compress=compress, **extra
        )
    except (BagError, ParameterError, OSError) as exc:
        result.status, result.error = "error", _one_line(exc)
    except KeyboardInterrupt:
        result.status = "interrupted"
    except Exception as exc:  # a bug: report it with where it happened, keep the other bags going
        where = traceback.extract_tb(exc.__traceback__)[-1]
        result.status = "error"
        result.error = _one_line(f"{type(exc).__name__}: {exc} ({Path(where.filename).name}:{where.lineno})")
    else:
        result.status = "interrupted" if summary.interrupted else "ok"
        result.imu_samples, result.fixes = summary.imu_samples, summary.fixes
        result.fused = max(summary.corrections_sent - 1, 0)  # the first correction is the alignment
        result.odometry = summary.written.get("/odometry/filtered", 0)
        result.warnings = list(summary.warnings)
    result.wall_time = time.perf_counter() - t0
    result.duration = _bag_span(bag)
    return result


# --------------------------------------------------------------------------- worker processes

_QUEUE: Any = None  # progress queue of a worker process (set by the pool initializer)


def _init_worker(q: Any) -> None:
    global _QUEUE
    _QUEUE = q
    # Idle workers ignore Ctrl-C (which the whole process group gets); a running replay takes it
    # (see _run_job), closes its output bag and returns "interrupted".
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_job(index: int, kwargs: dict[str, Any]) -> BagResult:
    q = _QUEUE

    def progress(fraction: float) -> None:
        if q is not None:
            q.put((index, fraction))

    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return replay_one(progress=progress, **kwargs)
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


# --------------------------------------------------------------------------- progress display


class BatchProgress:
    """Combined progress of a batch: bags done, running bags' fractions, IMU samples/s, ETA.

    On a terminal one line is redrawn; elsewhere one line per finished bag.

    Parameters
    ----------
    samples : sequence of int
        Expected IMU samples per bag (from the metadata), for rates and the ETA.
    stream : text stream, optional
        ``sys.stderr`` by default.
    enabled : bool
        False makes it silent.
    """

    def __init__(self, samples: Sequence[int], stream: TextIO | None = None, enabled: bool = True) -> None:
        self.samples = list(samples)
        self.fraction = [0.0] * len(self.samples)
        self.done: list[BagResult | None] = [None] * len(self.samples)
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self._start = time.monotonic()
        self._last = -math.inf
        self._width = 0

    def update(self, index: int, fraction: float) -> None:
        """Bag ``index`` is ``fraction`` done."""
        self.fraction[index] = min(max(fraction, 0.0), 1.0)
        self._draw(force=False)

    def finished(self, index: int, result: BagResult) -> None:
        """Bag ``index`` has finished with ``result``."""
        self.fraction[index] = 1.0
        self.done[index] = result
        if self.enabled and not self.tty:
            n = sum(r is not None for r in self.done)
            what = (
                f"ok in {result.wall_time:.1f} s ({result.samples_per_second:.0f} IMU samples/s)"
                if result.status == "ok"
                else f"{result.status}{': ' + result.error if result.error else ''}"
            )
            self.stream.write(f"[{n}/{len(self.done)}] {Path(result.bag).name}: {what}\n")
            self.stream.flush()
        self._draw(force=True)

    def line(self) -> str:
        """The progress line."""
        n = len(self.samples)
        finished = sum(r is not None for r in self.done)
        running = [
            f"{100 * f:.0f}%" for f, r in zip(self.fraction, self.done, strict=True) if r is None and f > 0
        ]
        processed = sum(s * f for s, f in zip(self.samples, self.fraction, strict=True))
        total = max(sum(self.samples), 1)
        elapsed = time.monotonic() - self._start
        rate = processed / elapsed if elapsed > 0 else 0.0
        eta = (total - processed) / rate if rate > 0 else math.nan
        busy = f" running [{' '.join(running)}]" if running else ""
        return (
            f"replay: {finished}/{n} bags{busy}, {rate:,.0f} IMU samples/s, "
            f"{format_duration(elapsed)} ETA {format_duration(eta)}"
        )

    def _draw(self, force: bool) -> None:
        if not (self.enabled and self.tty):
            return
        now = time.monotonic()
        if not force and now - self._last < 0.2:
            return
        self._last = now
        text = self.line()
        self.stream.write("\r" + text + " " * max(0, self._width - len(text)))
        self.stream.flush()
        self._width = len(text)

    def close(self) -> None:
        """End the progress line."""
        if self.enabled and self.tty and self._width:
            self._draw(force=True)
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------------- the batch


def _expected_samples(bag: Path, params: str | Path | None) -> int:
    """IMU messages of a bag from its metadata (0 if unknown)."""
    from insgps_ros.bag import BagError, BagReader
    from insgps_ros.graph.params import FUSION, ParameterError, load_params

    try:
        if params is not None and str(params) == BAG_PARAMS:
            own = bag / BAG_PARAMS
            params = own if own.is_file() else None
        topic = str(load_params(params, FUSION)["imu_topic"])
        with BagReader(bag) as r:
            return r.message_count(topic) if topic in r.topics() else 0
    except (BagError, ParameterError, OSError):
        return 0


def output_paths(bags: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """One output bag per input, ``OUT_DIR/<input name>`` (without ``.mcap`` for a single file).

    Raises
    ------
    ValueError
        Two inputs with the same name, or an output that would be an input.
    """
    out_dir = Path(out_dir)
    outs = [out_dir / (Path(b).stem if Path(b).suffix in (".mcap", ".db3") else Path(b).name) for b in bags]
    names = [o.name for o in outs]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ValueError(f"several bags named {', '.join(dupes)}: their outputs in {out_dir} would collide")
    for b, o in zip(bags, outs, strict=True):
        if Path(b).resolve() == o.resolve():
            raise ValueError(f"output {o} would overwrite its input: choose another --out-dir")
    return outs


def replay_many(
    bags: Sequence[str | Path],
    out_dir: str | Path,
    params: str | Path | None = None,
    jobs: int | None = None,
    latency: float = 0.0,
    drop_every: int = 0,
    compress: bool = False,
    show_progress: bool = True,
    stream: TextIO | None = None,
    smooth: bool = False,
    scheduler: str | None = None,
) -> list[BagResult]:
    """Replay ``bags`` into ``out_dir/<bag name>``, ``jobs`` at a time in worker processes.

    Parameters
    ----------
    bags : sequence of str or Path
        Input bags.
    out_dir : str or Path
        Directory of the output bags (created).
    params : str or Path, optional
        Parameter file for every bag, or :data:`BAG_PARAMS` for each bag's own.
    jobs : int, optional
        Worker processes; default the number of CPUs, at most one per bag.
        ``jobs=1`` still uses one worker process (a crash cannot take the caller down).
        Not used with ``scheduler`` (the cluster's workers set the parallelism).
    latency, drop_every, compress, smooth
        As for :func:`replay_one`.
    show_progress : bool
        Draw the combined progress line (:class:`BatchProgress`).
    stream : text stream, optional
        Where progress goes (``sys.stderr``).
    scheduler : str, optional
        Address of a Dask distributed scheduler (``tcp://host:8786``): one task
        per bag on its workers instead of local processes.

    Returns
    -------
    list of BagResult
        In the order of ``bags``. On Ctrl-C the running replays close their
        output bags (status ``interrupted``), bags not started are ``cancelled``.

    Raises
    ------
    ValueError
        Output names collide (see :func:`output_paths`).
    ClusterError
        ``scheduler`` given and dask.distributed missing or the scheduler unreachable.
    """
    bags = [Path(b) for b in bags]
    outs = output_paths(bags, out_dir)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    common = dict(
        params=None if params is None else str(params),
        latency=latency,
        drop_every=drop_every,
        compress=compress,
        smooth=smooth,
    )
    tasks = [
        dict(bag=str(bag.resolve()), out=str(out.resolve()), **common)
        for bag, out in zip(bags, outs, strict=True)
    ]
    display = BatchProgress([_expected_samples(b, params) for b in bags], stream, enabled=show_progress)
    try:
        if scheduler is not None:
            results = _run_on_cluster(scheduler, tasks, display)
        else:
            results = _run_locally(max(1, min(jobs or os.cpu_count() or 1, len(bags))), tasks, display)
    finally:
        display.close()
    return [
        r if r is not None else BagResult(t["bag"], t["out"], "cancelled")
        for r, t in zip(results, tasks, strict=True)
    ]


def _run_locally(jobs: int, tasks: list[dict[str, Any]], display: BatchProgress) -> list[BagResult | None]:
    """The tasks in ``jobs`` worker processes of this machine."""
    results: list[BagResult | None] = [None] * len(tasks)
    ctx = multiprocessing.get_context("spawn")  # clean workers: no inherited locks, threads or handlers
    q = ctx.Queue()
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(q,))
    pending: dict[Future[BagResult], int] = {pool.submit(_run_job, i, kw): i for i, kw in enumerate(tasks)}
    try:
        while pending:
            finished, _ = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            _drain(q, display)
            for fut in finished:
                i = pending.pop(fut)
                results[i] = _result_of(fut, tasks[i])
                display.finished(i, results[i])  # type: ignore[arg-type]
    except KeyboardInterrupt:
        # The workers got the Ctrl-C too: running replays close their bags and return.
        for fut in pending:
            fut.cancel()
        for fut, i in pending.items():
            if fut.cancelled():
                results[i] = BagResult(tasks[i]["bag"], tasks[i]["out"], status="cancelled")
            else:
                try:
                    results[i] = fut.result(timeout=60.0)
                except Exception:
                    results[i] = BagResult(tasks[i]["bag"], tasks[i]["out"], status="interrupted")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        q.close()
    return results


# --------------------------------------------------------------------------- a Dask cluster

#: Seconds between two progress reports of a task on a cluster (each is a message to the scheduler).
CLUSTER_PROGRESS_PERIOD = 0.5


def _run_cluster_job(index: int, kwargs: dict[str, Any], queue_name: str) -> BagResult:
    """One bag on a Dask worker, its progress put on the ``distributed.Queue`` ``queue_name``."""
    from distributed import Queue

    q = Queue(queue_name)
    last = [-math.inf]

    def progress(fraction: float) -> None:
        now = time.monotonic()
        if now - last[0] >= CLUSTER_PROGRESS_PERIOD:
            last[0] = now
            q.put((index, fraction))

    return replay_one(progress=progress, **kwargs)


def _run_on_cluster(
    address: str, tasks: list[dict[str, Any]], display: BatchProgress
) -> list[BagResult | None]:
    """The tasks on the Dask distributed cluster whose scheduler is at ``address``."""
    try:
        from distributed import Client, Queue
    except ImportError:
        raise ClusterError(
            "--scheduler needs dask.distributed: pip install -r requirements-cluster.txt"
        ) from None
    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {_one_line(exc)}") from None
    results: list[BagResult | None] = [None] * len(tasks)
    run = uuid.uuid4().hex[:8]
    with client:
        q = Queue(f"insgps-progress-{run}", client=client)
        pending = {
            client.submit(
                _run_cluster_job, i, kw, q.name, key=f"insgps-replay-{i}-{Path(kw['bag']).name}-{run}",
                pure=False, retries=0,
            ): i
            for i, kw in enumerate(tasks)
        }  # fmt: skip
        try:
            while pending:
                time.sleep(0.2)
                for index, fraction in q.get(batch=True):
                    display.update(index, fraction)
                for fut in [f for f in pending if f.done()]:
                    i = pending.pop(fut)
                    results[i] = _result_of(fut, tasks[i])
                    display.finished(i, results[i])  # type: ignore[arg-type]
        except KeyboardInterrupt:
            # A cluster's workers do not get this Ctrl-C: the tasks are cancelled; a replay already
            # running there ends where the worker stops it (its output bag may be incomplete).
            client.cancel(list(pending))
            for fut, i in pending.items():
                status = "interrupted" if fut.status == "processing" else "cancelled"
                results[i] = BagResult(tasks[i]["bag"], tasks[i]["out"], status=status)
    return results


def _drain(q: Any, display: BatchProgress) -> None:
    while True:
        try:
            index, fraction = q.get_nowait()
        except queue.Empty:
            return
        display.update(index, fraction)


def _result_of(fut: Any, task: dict[str, Any]) -> BagResult:
    """The task's result; a worker that died (killed, out of memory, package missing) is an error row."""
    try:
        return fut.result()
    except Exception as exc:
        return BagResult(task["bag"], task["out"], status="error", error=_one_line(f"worker failed: {exc!r}"))


# --------------------------------------------------------------------------- summary


def format_table(results: Sequence[BagResult]) -> str:
    """The summary table: bag, IMU samples, bag duration, wall time, x real time, fixes fused, status."""
    header = ("bag", "IMU samples", "duration s", "wall s", "x real time", "fused/fixes", "status")
    rows = []
    for r in results:
        status = r.status if r.status != "error" else f"error: {r.error}"
        if r.warnings and r.status == "ok":
            status += f" ({len(r.warnings)} warning{'s' * (len(r.warnings) > 1)})"
        rt = r.realtime_factor
        rows.append(
            (
                Path(r.bag).name,
                f"{r.imu_samples:,}",
                f"{r.duration:.1f}",
                f"{r.wall_time:.1f}",
                "-" if math.isnan(rt) or r.status != "ok" else f"{rt:.0f}",
                f"{r.fused}/{r.fixes}",
                status,
            )
        )
    ok = [r for r in results if r.status == "ok"]
    samples = sum(r.imu_samples for r in ok)
    rows.append(
        (
            "total",
            f"{samples:,}",
            f"{sum(r.duration for r in ok):.1f}",
            "",
            "",
            "",
            f"{len(ok)}/{len(results)} ok",
        )
    )
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
    right = {1, 2, 3, 4, 5}

    def fmt(cells: Sequence[str]) -> str:
        return "  ".join(
            c.rjust(w) if i in right else c.ljust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        )

    lines = [fmt(header), "  ".join("-" * w for w in widths)]
    lines += [fmt(r) for r in rows[:-1]]
    lines += ["  ".join("-" * w for w in widths), fmt(rows[-1])]
    return "\n".join(line.rstrip() for line in lines)


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def write_summary(results: Sequence[BagResult], path: str | Path, wall_time: float) -> None:
    """The results as JSON (one object per bag, plus the batch's wall time)."""
    doc = {
        "wall_time": wall_time,
        "bags": [asdict(r) | {"realtime_factor": _finite(r.realtime_factor)} for r in results],
    }
    Path(path).write_text(json.dumps(doc, indent=2, default=str) + "\n")
