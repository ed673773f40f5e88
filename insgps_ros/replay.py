"""Offline host of the node graph: simulate scenarios into bags, replay bags through the components.

:func:`replay_bag` is what ``insgps replay`` runs: the same components as the
live nodes (``ins_node``, the free ``ins_node`` in ``/ins_free`` and
``fusion_node``), wired as the live graph wires them, fed from a recorded
rosbag2 bag in log-time order. Every topic they publish is written to the
output bag, together with the input topics, so the output is self-contained.

The closed loop (``/ins/reset``, ``/ins/imu_bias``) can be given a transport
latency and a loss pattern, to check that the fused output does not depend on
them (DESIGN.md section 5).
"""

from __future__ import annotations

import functools
import struct
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from itertools import repeat
from pathlib import Path
from typing import TypeVar

import numpy as np
import yaml
from numpy.typing import NDArray

from insgps_ros.bag import BagError, BagMessage, BagReader, BagWriter, RecordBlock
from insgps_ros.bag.common import one_line
from insgps_ros.graph.blocks import Encoder, imu_block_from_cdr, imu_samples_from_cdr
from insgps_ros.graph.cdr import diagnostics_to_cdr, fix_to_cdr, imu_to_cdr, odom_to_cdr
from insgps_ros.graph.frames import BODY_FRAME, EARTH_FRAME, MapFrame
from insgps_ros.graph.fusion import FusionComponent
from insgps_ros.graph.gps_sim import GpsSimComponent
from insgps_ros.graph.history import Rows
from insgps_ros.graph.imu_sim import ImuSimComponent
from insgps_ros.graph.ins import InsComponent
from insgps_ros.graph.msgs import (
    fix_from_msg,
    fix_to_msg,
    imu_from_msg,
    imu_to_msg,
    odom_to_msg,
    pose_from_msg,
    tf_to_msg,
    velocity_from_msg,
    velocity_to_msg,
)
from insgps_ros.graph.outputs import EpochRecord, FusedRun, FusedState, FusionOutput, InsRun
from insgps_ros.graph.params import FUSION, INS, imu_error_states, load_params
from insgps_ros.graph.types import (
    MSGTYPE_DIAGNOSTIC_ARRAY,
    MSGTYPE_IMU,
    MSGTYPE_NAVSATFIX,
    MSGTYPE_ODOMETRY,
    MSGTYPE_POSE_COV_STAMPED,
    MSGTYPE_TF,
    MSGTYPE_TWIST_COV_STAMPED,
    STAMPS,
    ImuSample,
    Odom,
    SampleArrays,
    t_to_ns,
)
from insgps_ros.nav.loosely_coupled import FilterConfig
from insgps_ros.nav.strapdown import NavState
from insgps_ros.sim.scenario import GNSS_VELOCITY_TOPIC, load_scenario, matching_parameters, simulate

#: Output topics of the estimation nodes: name -> (type, offered QoS).
OUTPUT_TOPICS: dict[str, tuple[str, str]] = {
    "/odometry/filtered": (MSGTYPE_ODOMETRY, "reliable"),
    "/gps/filtered": (MSGTYPE_NAVSATFIX, "reliable"),
    "/odometry/gps": (MSGTYPE_ODOMETRY, "reliable"),
    "/datum": (MSGTYPE_NAVSATFIX, "latched"),
    "/ins/odom": (MSGTYPE_ODOMETRY, "reliable"),
    "/ins_free/odom": (MSGTYPE_ODOMETRY, "reliable"),
    "/ins/reset": (MSGTYPE_ODOMETRY, "reliable"),
    "/ins/imu_bias": (MSGTYPE_IMU, "reliable"),
    "/diagnostics": (MSGTYPE_DIAGNOSTIC_ARRAY, "reliable"),
}
#: Topics of a simulated bag.
SIM_TOPICS: dict[str, tuple[str, str]] = {
    "/imu/data": (MSGTYPE_IMU, "sensor"),
    "/gps/fix": (MSGTYPE_NAVSATFIX, "sensor"),
    "/ground_truth/odom": (MSGTYPE_ODOMETRY, "reliable"),
}
#: GNSS Doppler velocity in a simulated bag, when the scenario's receiver gives it
#: (``gnss.velocity_sigma > 0``); ``insgps_params.yaml`` then sets ``gnss_velocity_topic`` to it.
SIM_VELOCITY_TOPIC = (GNSS_VELOCITY_TOPIC, MSGTYPE_TWIST_COV_STAMPED, "sensor")
#: Name of the parameter file ``simulate`` writes into the bag directory, and ``replay`` into its
#: output (the parameters it ran with: ``insgps report`` reads them from there).
SIM_PARAMS_FILE = "insgps_params.yaml"
#: ``/tf`` in the output when ``publish_tf`` is set.
TF_TOPIC = ("/tf", MSGTYPE_TF, "tf")
#: Frame and child frame of ``/ins/odom`` and ``/ins_free/odom``.
INS_FRAMES = (EARTH_FRAME, BODY_FRAME)
#: ``/ins/imu_scale`` (scale-factor estimates, sensor_msgs/Imu) when the fusion has scale-factor states.
SCALE_TOPIC = ("/ins/imu_scale", MSGTYPE_IMU, "reliable")
#: A ``set_pose`` topic in the input bag (geometry_msgs/PoseWithCovarianceStamped) is applied.
SET_POSE_TOPIC = "/set_pose"


# ---------------------------------------------------------------------------------------- simulate


def simulate_bag(
    scenario: str | Path,
    out: str | Path,
    seed: int = 0,
    duration: float | None = None,
    outages: tuple[tuple[float, float], ...] = (),
    compress: bool = False,
) -> Path:
    """Simulate a scenario into a rosbag2 MCAP bag (``/imu/data``, ``/gps/fix``, ``/ground_truth/odom``).

    With a receiver that gives Doppler velocities (scenario ``gnss.velocity_sigma > 0``)
    also ``/gps/vel`` (:data:`SIM_VELOCITY_TOPIC`, ENU m/s with covariance, on the
    valid fix epochs).

    Also writes ``OUT/insgps_params.yaml``: a ROS 2 parameter file that matches
    the simulated sensors (IMU grade, lever arm, GNSS error model, initial
    heading, and the datum of ``/ground_truth/odom``'s ``map`` frame).

    Parameters
    ----------
    scenario : str or Path
        Scenario name or YAML path.
    out : str or Path
        Bag directory to create.
    seed : int
        Seed of the sensor errors.
    duration : float, optional
        Override of the scenario duration, s.
    outages : tuple of (start, end)
        Extra GNSS outages, s.
    compress : bool
        zstd chunk compression.

    Returns
    -------
    Path
        The bag directory.
    """
    sc = load_scenario(scenario)
    if duration is not None:
        sc = replace(sc, profile=replace(sc.profile, duration=float(duration)))
    if outages:
        sc = replace(sc, gnss=replace(sc.gnss, outages=tuple(sc.gnss.outages) + tuple(outages)))
    run = simulate(sc, seed)
    imu, gps = ImuSimComponent(run), GpsSimComponent(run)
    out = Path(out)
    with BagWriter(out, compress=compress, chunk_span=None) as w:  # (a killed simulation is run again)
        for name, (msgtype, qos) in SIM_TOPICS.items():
            w.add_topic(name, msgtype, qos)
        if gps.has_velocity:
            w.add_topic(*SIM_VELOCITY_TOPIC)
        types = w.types
        for t in run.t_imu:
            for sample, truth in imu.until(float(t)):
                ns = t_to_ns(sample.t)
                w.write("/imu/data", imu_to_msg(types, sample), ns)
                w.write("/ground_truth/odom", odom_to_msg(types, truth), ns)
            for fix in gps.until(float(t)):
                w.write("/gps/fix", fix_to_msg(types, fix), t_to_ns(fix.t))
            for vel in gps.velocities_until(float(t)):
                w.write(SIM_VELOCITY_TOPIC[0], velocity_to_msg(types, vel), t_to_ns(vel.t))
    params = matching_parameters(run)
    header = f"# insgps_ros parameters matching the simulated scenario {sc.name!r} (seed {seed}).\n"
    (out / SIM_PARAMS_FILE).write_text(header + yaml.safe_dump({"/**": {"ros__parameters": params}}))
    return out


def write_params(path: Path, values: dict, what: str) -> None:
    """A ROS 2 parameter file (``/**``) with ``values`` (every schema key), e.g. next to a replay's output."""
    body = {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in values.items()}
    path.write_text(f"# insgps_ros: {what}.\n" + yaml.safe_dump({"/**": {"ros__parameters": body}}))


# ------------------------------------------------------------------------------------------ replay


@dataclass
class Loop:
    """Transport of the closed-loop corrections in the replay.

    Attributes
    ----------
    latency : float
        Delay of ``/ins/reset`` and ``/ins/imu_bias``, s (delivered before the
        first IMU sample stamped at or after ``stamp + latency``).
    drop_every : int
        Lose every n-th correction (both messages; the initialising one is kept); 0 keeps all.
    """

    latency: float = 0.0
    drop_every: int = 0


@dataclass
class ReplaySummary:
    """What a replay did."""

    input: Path
    output: Path
    imu_samples: int = 0
    fixes: int = 0
    written: dict[str, int] = field(default_factory=dict)
    corrections_sent: int = 0
    corrections_dropped: int = 0
    aligned_at: float | None = None
    fixes_fused: int = 0  # accepted by the filter
    not_fused: str | None = None  # why nothing was fused (one line), None if fixes were
    wall_time: float = 0.0
    smoothing_time: float = 0.0  # part of wall_time spent smoothing (``smooth=True``), s
    interrupted: bool = False
    warnings: list[str] = field(default_factory=list)
    #: Input records that did not decode, per topic (skipped; one warning per topic).
    undecodable: dict[str, int] = field(default_factory=dict)
    #: Why reading the input stopped before its end (damaged data), None if it did not.
    read_error: str | None = None


def replay_bag(
    bag: str | Path,
    out: str | Path,
    params: str | Path | None = None,
    loop: Loop | None = None,
    progress: Callable[[float], None] | None = None,
    log: Callable[[int, str], None] | None = None,
    compress: bool = False,
    recorder: Callable[[EpochRecord], None] | None = None,
    smooth: bool = False,
) -> ReplaySummary:
    """Run the INS, free-INS and fusion components over a recorded bag.

    Parameters
    ----------
    bag : str or Path
        Input rosbag2 directory (or ``.mcap`` file) with at least the IMU topic.
    out : str or Path
        Output bag directory to create.
    params : str or Path, optional
        ROS 2 parameter file (the same as for the live nodes).
    loop : Loop, optional
        Latency and loss of the corrections.
    progress : callable, optional
        Called with the fraction of input messages done.
    log : callable, optional
        Called with ``(level, line)`` for the fusion's log lines.
    compress : bool
        zstd-compress the output's MCAP chunks.
    recorder : callable, optional
        Receives the fusion's :class:`~insgps_ros.graph.fusion.EpochRecord` at
        alignment and at every accepted update (input of the smoother).
    smooth : bool
        Also run the forward-backward smoother (:mod:`insgps_ros.smoother`) and
        write ``/odometry/smoothed`` and ``/gps/smoothed`` into the output.

    Returns
    -------
    ReplaySummary
        ``interrupted`` is set if Ctrl-C stopped the replay; the output bag is
        closed and readable either way.

    Notes
    -----
    The first call in a process raises glibc's malloc mmap and trim thresholds
    for the whole process (64 and 256 MiB; :func:`_keep_heap`): the block path's
    MB-sized arrays are then reused instead of mapped and faulted in anew.

    Raises
    ------
    BagError
        Unreadable input, no IMU topic or no IMU messages.
    insgps_ros.graph.params.ParameterError
        Invalid parameter file.
    """
    values = load_params(params, FUSION)
    ins_values = load_params(params, INS)
    loop = loop or Loop()
    _keep_heap()
    t_start = time.perf_counter()
    summary = ReplaySummary(Path(bag), Path(out))
    with BagReader(bag) as reader:
        imu_topic, gnss_topic = str(values["imu_topic"]), str(values["gnss_topic"])
        vel_topic = str(values["gnss_velocity_topic"]) or None
        reader.require_topic(imu_topic)
        if reader.message_count(imu_topic) == 0:
            damage = f" ({reader.damage})" if reader.damage else ""
            raise BagError(f"{bag}: no messages on {imu_topic}: nothing to replay{damage}")
        if reader.damage:
            summary.warnings.append(reader.damage)
        topics = reader.topics()
        no_gnss = None
        if gnss_topic not in topics:
            fixes = ", ".join(sorted(n for n, t in topics.items() if t == MSGTYPE_NAVSATFIX)) or "none"
            no_gnss = f"no {gnss_topic} in {bag} (NavSatFix topics: {fixes}): set gnss_topic"
        if vel_topic is not None and vel_topic not in topics:
            summary.warnings.append(f"no {vel_topic} (gnss_velocity_topic) in {bag}: positions only")
        # Corrections delivered at once and none lost: one mechanisation serves the INS and the fusion.
        fast = _blocks(loop)
        graph: _Graph | _BlockGraph = (
            _BlockGraph(values, ins_values, summary) if fast else _Graph(values, ins_values, loop, summary)
        )
        graph.fusion.recorder = recorder
        smoothing = _Smoothing(graph.fusion, Path(out), recorder, progress) if smooth else None
        if smoothing is not None:
            progress = smoothing.forward_progress
        total = max(reader.message_count(), 1)
        # The inputs are copied, but for what this replay writes itself (a replay of an output bag).
        produced = {*OUTPUT_TOPICS, TF_TOPIC[0], SCALE_TOPIC[0]}
        scale_states = imu_error_states(values).n_scale_states > 0
        copied = {name: msgtype for name, msgtype in topics.items() if name not in produced}
        with BagWriter(out, compress=compress) as w:
            for name, msgtype in copied.items():
                w.add_topic(name, msgtype, "sensor" if name in (imu_topic, gnss_topic) else "reliable")
            for name, (msgtype, qos) in OUTPUT_TOPICS.items():
                w.add_topic(name, msgtype, qos)
            if values["publish_tf"]:
                w.add_topic(*TF_TOPIC)
            if scale_states:
                w.add_topic(*SCALE_TOPIC)
            set_pose = SET_POSE_TOPIC if topics.get(SET_POSE_TOPIC) == MSGTYPE_POSE_COV_STAMPED else None
            if smoothing is not None:
                smoothing.add_topics(w)
            graph.writer = w
            try:
                inputs = (imu_topic, gnss_topic, vel_topic, set_pose)
                if isinstance(graph, _BlockGraph):
                    _block_loop(graph, reader, copied, inputs, progress, total)
                else:
                    _message_loop(graph, reader, copied, inputs, progress, total)
            except KeyboardInterrupt:
                summary.interrupted = True
            if summary.read_error is not None:
                summary.warnings.append(f"{summary.read_error}; replayed what came before it")
            _undecodable_warnings(summary, graph.undecodable)
            if smoothing is not None:
                smoothing.run(w, bag, summary)
            summary.written = {name: w.message_count(name) for name in OUTPUT_TOPICS}
            if values["publish_tf"]:
                summary.written[TF_TOPIC[0]] = w.message_count(TF_TOPIC[0])
            if scale_states:
                summary.written[SCALE_TOPIC[0]] = w.message_count(SCALE_TOPIC[0])
            if smoothing is not None:
                summary.written |= {name: w.message_count(name) for name in smoothing.topics}
        write_params(Path(out) / SIM_PARAMS_FILE, values, f"the parameters insgps replay of {bag} ran with")
    summary.fixes_fused = graph.fusion.counters.fixes_accepted
    if not summary.interrupted:
        summary.not_fused = graph.fusion.nothing_fused()
        if summary.not_fused is not None:
            summary.not_fused = no_gnss or summary.not_fused
            summary.warnings.append(f"nothing fused: {summary.not_fused}")
    summary.wall_time = time.perf_counter() - t_start
    if log is not None:
        for level, line in graph.log:
            log(level, line)
    return summary


#: glibc ``mallopt`` parameters of the offline host (see :func:`_keep_heap`).
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3


@functools.cache  # (once per process)
def _keep_heap() -> None:
    """Let glibc's malloc keep freed memory for reuse in this process (once; nothing elsewhere).

    The block path allocates and frees arrays of some MB every block (the
    outputs of 2000 samples). glibc serves blocks above its mmap threshold
    (128 KiB, growing) with fresh mappings and returns them when freed, so the
    next block faults its pages in again: about 200 000 page faults and 0.35 s
    of system time per 20 minutes of 100 Hz data. With a 64 MiB threshold and
    trimming above 256 MiB they come from the heap and are reused; the peak
    resident memory stays what the live arrays need.
    """
    try:
        import ctypes

        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc
        return
    mallopt(_M_MMAP_THRESHOLD, 64 << 20)
    mallopt(_M_TRIM_THRESHOLD, 256 << 20)
    mallopt(_M_TOP_PAD, 16 << 20)


def _blocks(loop: Loop) -> bool:
    """True if the replay runs in blocks (:class:`_BlockGraph`): corrections without latency or loss."""
    return loop.latency <= 0.0 and not loop.drop_every


_T = TypeVar("_T")
#: What the decoders raise on a record that is no message of its type (DecodeError; a lazy bag
#: message's BagError "corrupt bag data"; rosbags' own errors).
UNDECODABLE = (BagError, ValueError, struct.error, IndexError, KeyError, TypeError, AttributeError)
_Inputs = tuple[str, str, "str | None", "str | None"]  # IMU, GNSS, GNSS velocity, set_pose topics


class _Undecodable:
    """Input records that do not decode: counted per topic, with the first one's reason and log time.

    The fusion counts them too (``messages_undecodable`` on /diagnostics, as live); the replay's
    summary says it once per topic, so the fusion's own log lines of them are left out.
    """

    def __init__(self, fusion: FusionComponent) -> None:
        self.counts: dict[str, int] = {}
        self.first: dict[str, str] = {}
        self.fusion = fusion

    def note(self, topic: str, exc: BaseException, stamp_ns: int | None = None) -> None:
        """One record of ``topic`` did not decode (``exc`` says why)."""
        self.fusion.on_undecodable(topic, one_line(exc))
        n = self.counts.get(topic, 0)
        self.counts[topic] = n + 1
        if n == 0:
            at = f" at log time {stamp_ns / 1e9:.3f} s" if stamp_ns is not None else ""
            reason = " ".join(str(exc).split())[:160] or type(exc).__name__
            self.first[topic] = f"{at}: {type(exc).__name__}: {reason}"


def _undecodable_warnings(summary: ReplaySummary, bad: _Undecodable) -> None:
    """One warning per input topic with records that did not decode."""
    summary.undecodable = dict(bad.counts)
    for topic, n in bad.counts.items():
        summary.warnings.append(
            f"{topic}: {n} undecodable record{'s' if n != 1 else ''} skipped (the first{bad.first[topic]})"
        )


def _readable(records: Iterator[_T], summary: ReplaySummary) -> Iterator[_T]:
    """The input's records up to damaged data, if any: the reason goes to ``summary.read_error``."""
    try:
        yield from records
    except BagError as exc:
        summary.read_error = str(exc)


def _on_input(
    graph: _Graph | _BlockGraph, inputs: _Inputs, topic: str, msg: BagMessage, stamp_ns: int
) -> None:
    """A message of an input other than the IMU (GNSS fix, GNSS velocity, set_pose) to the fusion.

    One that does not decode is counted (:class:`_Undecodable`) and skipped.
    """
    _, gnss_topic, vel_topic, _ = inputs
    try:
        if topic == gnss_topic:
            graph.summary.fixes += 1
            fix = fix_from_msg(msg)
        elif topic == vel_topic:
            vel = velocity_from_msg(msg)
        else:
            pose = pose_from_msg(msg)
    except UNDECODABLE as exc:
        graph.undecodable.note(topic, exc, stamp_ns)
        return
    if topic == gnss_topic:
        graph.emit(graph.fusion.on_fix(fix))
    elif topic == vel_topic:
        graph.emit(graph.fusion.on_velocity(vel))
    else:
        graph.emit(graph.fusion.on_set_pose(pose))


def _message_loop(
    graph: _Graph,
    reader: BagReader,
    copied: dict[str, str],
    inputs: _Inputs,
    progress: Callable[[float], None] | None,
    total: int,
) -> None:
    """The replay's message loop, one message at a time (corrections with latency or loss)."""
    imu_topic, gnss_topic, vel_topic, set_pose = inputs
    w = graph.writer
    assert w is not None
    for n, (topic, stamp_ns, msg) in enumerate(_readable(reader.messages(), graph.summary)):
        if topic in copied:
            w.write(topic, msg, stamp_ns)
        if topic == imu_topic:
            try:
                sample = imu_from_msg(msg)
            except UNDECODABLE as exc:
                graph.undecodable.note(topic, exc, stamp_ns)
                continue
            graph.imu(sample)
        elif topic in (gnss_topic, vel_topic, set_pose):
            _on_input(graph, inputs, topic, msg, stamp_ns)
        if progress is not None and n % 2000 == 0:
            progress(n / total)


def _block_loop(
    graph: _BlockGraph,
    reader: BagReader,
    copied: dict[str, str],
    inputs: _Inputs,
    progress: Callable[[float], None] | None,
    total: int,
) -> None:
    """The replay's message loop with IMU samples in blocks (between the other inputs' messages).

    The bag is read a :class:`~insgps_ros.bag.RecordBlock` at a time; IMU
    records and copied records go to the graph as rows of arrays, the
    messages of the other inputs (GNSS, GNSS velocity, set_pose) one by one,
    each after the IMU samples before it.
    """
    imu_topic, gnss_topic, vel_topic, set_pose = inputs
    events = {t for t in (gnss_topic, vel_topic, set_pose) if t}
    done = 0
    try:
        for block in _readable(reader.record_blocks(), graph.summary):
            # Per topic of the block: 1 IMU, 2 another input, 0 anything else.
            kinds = np.array([1 if t == imu_topic else 2 if t in events else 0 for t in block.topics])
            n = len(block)
            a = 0
            for e in [*np.flatnonzero(kinds[block.topic] == 2).tolist(), n]:
                if e > a:
                    graph.add_records(block, a, e, kinds, copied)
                    if graph.pending >= _BlockGraph.BLOCK:
                        graph.flush()
                if e == n:
                    break
                a = e + 1
                graph.flush()
                topic, stamp_ns, data = block.topics[block.topic[e]], int(block.ns[e]), block.record(e)
                if topic in copied:
                    graph.copy(topic, data, stamp_ns)
                msg = BagMessage(copied.get(topic) or MSGTYPE_NAVSATFIX, data, graph.typestore, reader.path)
                _on_input(graph, inputs, topic, msg, stamp_ns)
            done += n
            if progress is not None:
                progress(done / total)
    finally:
        graph.flush(final=True)


class _BlockGraph:
    """The estimation nodes of the live graph for corrections without latency or loss, in blocks.

    The INS node would compute exactly the states of the INS the fusion hosts
    (the same samples, the same corrections at the same samples), so there is
    one mechanisation: the fusion's (``share_ins``), whose states are
    ``/ins/odom``. IMU samples are decoded a block at a time (the samples
    between two GNSS messages), go through the components one by one, and the
    IMU-rate outputs of the block are encoded and written at once
    (:mod:`insgps_ros.graph.blocks`). The inputs are copied as blocks too.
    """

    #: Samples decoded and processed per block at most.
    BLOCK = 500
    #: Outputs are encoded and written every this many samples (numpy calls over whole arrays).
    WRITE = 2000

    def __init__(self, values: dict, ins_values: dict, summary: ReplaySummary) -> None:
        from insgps_ros.bag import typestore

        self.fusion = FusionComponent(values, share_ins=values["ins.mode"] != "internal", runs=True)
        self.imu_topic = str(values["imu_topic"])
        self.publish_ins = self.fusion.share_ins
        self.ins_free = InsComponent.from_params(ins_values, free=True)
        self.summary = summary
        self.writer: BagWriter | None = None
        self.typestore = typestore()
        self.log: list[tuple[int, str]] = []
        self.undecodable = _Undecodable(self.fusion)
        #: IMU records waiting for :meth:`flush`: rows (N, L) uint8, or a list of records of other layouts.
        self.block: list[NDArray | list[bytes]] = []
        self.pending = 0  # IMU records in ``block``
        #: Copied records per topic: ``(log times ns, rows or list of records)``.
        self._copies: dict[str, list[tuple[NDArray, NDArray | list[bytes]]]] = {}
        self.encoder = Encoder()
        # IMU-rate outputs waiting to be written: fused states, INS states and rates, free-INS arrays.
        self._fused: list[FusedState | FusedRun] = []
        self._ins: list[tuple[NavState, NDArray] | InsRun] = []
        self._free: list[tuple[list[float], NDArray, NDArray, NDArray, NDArray]] = []
        #: Samples the free INS has not integrated yet: once it is initialised it ignores every
        #: correction, so it takes them a write at a time (longer blocks integrate faster).
        self._free_in: list[tuple[Sequence[ImuSample], SampleArrays | None]] = []
        self._unwritten = 0  # IMU samples processed since the last write

    def add_records(self, block: RecordBlock, a: int, e: int, kinds: NDArray, copied: dict[str, str]) -> None:
        """Messages ``a`` to ``e - 1`` of ``block``: no other input among them (IMU and copied records)."""
        topic = block.topic[a:e]
        for k, name in enumerate(block.topics):
            if kinds[k] != 1 and name not in copied:
                continue
            index = np.flatnonzero(topic == k) + a
            if len(index) == 0:
                continue
            rows = block.rows(index)
            records: NDArray | list[bytes] = (
                rows if rows is not None else [block.record(i) for i in index.tolist()]
            )
            if kinds[k] == 1:
                self.block.append(records)
                self.pending += len(index)
            if name in copied:
                self._copies.setdefault(name, []).append((block.ns[index], records))

    def copy(self, topic: str, data: bytes, stamp_ns: int) -> None:
        """An input record copied into the output."""
        self._copies.setdefault(topic, []).append((np.array([stamp_ns], np.int64), [data]))

    def _write_copies(self) -> None:
        w = self.writer
        assert w is not None
        for topic, items in self._copies.items():
            if not items:
                continue
            if all(isinstance(r, np.ndarray) for _, r in items) and len({r.shape[1] for _, r in items}) == 1:
                rows = np.concatenate([r for _, r in items])  # type: ignore[misc]
                w.write_block(topic, np.concatenate([ns for ns, _ in items]), rows)
            else:
                for ns, records in items:
                    if isinstance(records, np.ndarray):
                        w.write_block(topic, ns, records)
                    else:
                        for d, k in zip(records, ns.tolist(), strict=True):
                            w.write_cdr(topic, d, k)
            items.clear()

    def _samples(self, parts: list[NDArray | list[bytes]]) -> tuple[Sequence[ImuSample], SampleArrays | None]:
        """The IMU samples of the records, and the same as arrays if every part decoded as a block.

        Records of one frame id that all decode as blocks give the samples as
        :class:`~insgps_ros.graph.history.Rows` of the arrays: a sample object
        is made only where a component reads one.
        """
        decoded = [_imu_block(records) for records in parts]
        blocks = [d for d in decoded if d is not None]
        if blocks and len(blocks) == len(parts) and len({d[3] for d in blocks}) == 1:
            t: list[float] = []
            for d in blocks:
                t.extend(STAMPS.remember_many(d[0]))
            t_a = np.array(t)
            f_a, w_a = np.concatenate([d[1] for d in blocks]), np.concatenate([d[2] for d in blocks])
            finite = np.isfinite(t_a) & np.isfinite(f_a).all(axis=1) & np.isfinite(w_a).all(axis=1)
            samples = Rows(functools.partial(ImuSample, frame_id=blocks[0][3]), t, f_a, w_a)
            return samples, SampleArrays(t_a, f_a, w_a, finite)
        out: list[ImuSample] = []  # (the components make the arrays of these if they need them)
        for records, part in zip(parts, decoded, strict=True):
            if part is None:  # per record: one that is no sensor_msgs/Imu is counted and left out
                rows = records if isinstance(records, list) else [r.tobytes() for r in records]
                out.extend(imu_samples_from_cdr(rows, lambda exc: self.undecodable.note(self.imu_topic, exc)))
            else:
                ns, fb, wb, frame_id = part
                tb = STAMPS.remember_many(ns)
                out.extend(map(ImuSample, tb, fb, wb, repeat(None, len(tb)), repeat(frame_id, len(tb))))
        return out, None

    def flush(self, final: bool = False) -> None:
        """Process the block of IMU samples; write outputs every :attr:`WRITE` samples and if ``final``."""
        parts, self.block, self.pending = self.block, [], 0
        samples, arrays = self._samples(parts) if parts else ([], None)
        self.summary.imu_samples += len(samples)
        out = self.fusion.on_imu_block(samples, arrays)
        self.emit(out, block=True)
        # After the fusion: an initialising correction in this block reaches the free INS first.
        if samples:
            self._free_in.append((samples, arrays))
        if not self.ins_free.initialised:
            self._step_free()
        self._fused.extend(out.fused)
        self._ins.extend(out.ins)
        self._unwritten += len(samples)
        if final or self._unwritten >= self.WRITE:
            self._step_free()
            self._write_copies()
            self._write_states()
            self._unwritten = 0

    def _step_free(self) -> None:
        """The free INS integrates the samples waiting for it, in one call."""
        parts, self._free_in = self._free_in, []
        if not parts:
            return
        samples, arrays = parts[0]
        if len(parts) > 1:
            lengths = [len(s) for s, _ in parts]
            part = np.repeat(np.arange(len(parts)), lengths).tolist()
            index = np.concatenate([np.arange(n) for n in lengths]).tolist()
            samples = Rows(lambda p, i: parts[p][0][i], part, index)  # (made where the INS reads one)
            arrays = None
            if all(a is not None for _, a in parts):
                arrays = SampleArrays(
                    *(np.concatenate([getattr(a, k) for _, a in parts]) for k in ("t", "f", "w", "finite"))
                )
        free = self.ins_free.step_block(samples, arrays)
        if len(free):
            self._free.append(free.arrays())

    def _free_may_loop(self) -> bool:
        """Whether the samples waiting for the free INS may go back in time (a loop: it would wait for
        the next initialising correction again); without arrays, assumed so."""
        arrays = [a for _, a in self._free_in]
        if any(a is None for a in arrays):
            return True
        t = np.concatenate([[self.ins_free.gate.last_t], *(a.t for a in arrays if a is not None)])
        return bool(np.any(~(np.diff(t) > 0.0)))

    def _write_states(self) -> None:
        """Encode and write the IMU-rate outputs waiting (``/ins/odom``, ``/ins_free/odom``, fused)."""
        w = self.writer
        assert w is not None
        enc = self.encoder
        fused, ins, free = self._fused, self._ins, self._free
        self._fused, self._ins, self._free = [], [], []
        if ins and self.publish_ins:
            runs = [
                (x.t, x.r_e, x.v_e, x.C_b_e, x.w_ib_b)
                if isinstance(x, InsRun)
                else ([x[0].t], x[0].r_e[None], x[0].v_e[None], x[0].C_b_e[None], x[1][None])
                for x in ins
            ]
            w.write_block("/ins/odom", *enc.ins_arrays(*_joined(runs), *INS_FRAMES))
        if free:
            w.write_block("/ins_free/odom", *enc.ins_arrays(*_joined(free), *INS_FRAMES))
        for ns, odom, fix in enc.fused(fused):
            w.write_block("/odometry/filtered", ns, odom)
            w.write_block("/gps/filtered", ns, fix)

    def emit(self, out: FusionOutput, block: bool = False) -> None:
        """Write a fusion output's messages but the IMU-rate ones of a block; route its corrections."""
        w = self.writer
        assert w is not None
        types = w.types
        if not block:  # (written with the block's, in stamp order)
            self._fused.extend(out.fused)
            self._ins.extend(out.ins)
        for t, statuses in out.diagnostics:
            w.write_cdr("/diagnostics", diagnostics_to_cdr(t, statuses), t_to_ns(t))
        for o in out.gps_odom:
            w.write_cdr("/odometry/gps", odom_to_cdr(o), t_to_ns(o.t))
        for d in out.datum:
            w.write_cdr("/datum", fix_to_cdr(d), t_to_ns(d.t))
        k = 0
        while k < len(out.tf):  # one /tf message per output (a block holds many): the transforms of a stamp
            end = k + 1
            while end < len(out.tf) and out.tf[end].t == out.tf[k].t:
                end += 1
            w.write(TF_TOPIC[0], tf_to_msg(types, out.tf[k:end]), t_to_ns(out.tf[k].t))
            k = end
        for reset, bias in zip(out.reset, out.bias, strict=True):
            w.write_cdr("/ins/reset", odom_to_cdr(reset), t_to_ns(reset.t))
            w.write_cdr("/ins/imu_bias", imu_to_cdr(bias), t_to_ns(bias.t))
            self.summary.corrections_sent += 1
            if self.summary.aligned_at is None:
                self.summary.aligned_at = reset.t
            if self._free_in and self._free_may_loop():
                self._step_free()  # (the samples before the correction first)
            self.ins_free.on_reset(reset)  # (the hosted INS has applied it)
        self.log.extend(out.log)


def _imu_block(records: NDArray | list[bytes]) -> tuple[NDArray, NDArray, NDArray, str] | None:
    """:func:`~insgps_ros.graph.blocks.imu_block_from_cdr`, None where it fails (then decoded one by one)."""
    try:
        return imu_block_from_cdr(records)
    except Exception:
        return None


def _joined(
    runs: list[tuple[list[float], NDArray, NDArray, NDArray, NDArray]],
) -> tuple[list[float], tuple[NDArray, NDArray, NDArray, NDArray]]:
    """Runs of INS states ``(t, r_e, v_e, C_b_e, w_ib_b)`` as one: the stamps and the four arrays."""
    t = [x for run in runs for x in run[0]]
    return t, tuple(np.concatenate([run[k] for run in runs]) for k in range(1, 5))  # type: ignore[return-value]


class _Graph:
    """The estimation nodes wired as in the live graph, writing what they publish."""

    def __init__(self, values: dict, ins_values: dict, loop: Loop, summary: ReplaySummary) -> None:
        self.internal = values["ins.mode"] == "internal"
        self.fusion = FusionComponent(values)
        self.ins = None if self.internal else InsComponent.from_params(ins_values, free=False)
        self.ins_free = InsComponent.from_params(ins_values, free=True)
        self.loop = loop
        self.summary = summary
        self.writer: BagWriter | None = None
        self.log: list[tuple[int, str]] = []
        self.undecodable = _Undecodable(self.fusion)
        self._queue: list[tuple[float, Odom, ImuSample, ImuSample | None]] = []
        self._n_corrections = 0

    def imu(self, s: ImuSample) -> None:
        """One /imu/data sample: deliver due corrections, then INS, free INS, fusion."""
        self.summary.imu_samples += 1
        while self._queue and self._queue[0][0] <= s.t + 1e-9:
            _, reset, bias, scale = self._queue.pop(0)
            self._deliver(reset, bias, scale)
        if self.ins is not None:
            odom = self.ins.on_imu(s)
            if odom is not None:
                self._write("/ins/odom", odom)
        free = self.ins_free.on_imu(s)
        if free is not None:
            self._write("/ins_free/odom", free)
        self.emit(self.fusion.on_imu(s))
        if self.ins is not None and odom is not None:
            self.emit(self.fusion.on_ins_odom(odom))

    def _deliver(self, reset: Odom, bias: ImuSample, scale: ImuSample | None = None) -> None:
        if self.ins is not None:
            if scale is not None:
                self.ins.on_scale(scale, reintegrate=False)
            self.ins.on_bias(bias)
            self.ins.on_reset(reset)
        self.ins_free.on_reset(reset)

    def emit(self, out: FusionOutput) -> None:
        """Write a fusion output and route its corrections to the INS instances."""
        w = self.writer
        assert w is not None
        types = w.types
        for o in out.odom:
            self._write("/odometry/filtered", o)
        for f in out.fix:
            w.write_cdr("/gps/filtered", fix_to_cdr(f), t_to_ns(f.t))
        for t, statuses in out.diagnostics:
            w.write_cdr("/diagnostics", diagnostics_to_cdr(t, statuses), t_to_ns(t))
        for o in out.gps_odom:
            self._write("/odometry/gps", o)
        for d in out.datum:
            w.write_cdr("/datum", fix_to_cdr(d), t_to_ns(d.t))
        if out.tf:
            w.write(TF_TOPIC[0], tf_to_msg(types, out.tf), t_to_ns(out.tf[0].t))
        scales: list[ImuSample | None] = list(out.scale) if out.scale else [None] * len(out.reset)
        for reset, bias, scale in zip(out.reset, out.bias, scales, strict=True):
            w.write_cdr("/ins/reset", odom_to_cdr(reset), t_to_ns(reset.t))
            w.write_cdr("/ins/imu_bias", imu_to_cdr(bias), t_to_ns(bias.t))
            if scale is not None:
                w.write_cdr(SCALE_TOPIC[0], imu_to_cdr(scale), t_to_ns(scale.t))
            self.summary.corrections_sent += 1
            first = self._n_corrections == 0
            self._n_corrections += 1
            if self.summary.aligned_at is None:
                self.summary.aligned_at = reset.t
            d = self.loop.drop_every
            if not first and d and self._n_corrections % d == 0:
                self.summary.corrections_dropped += 1
                continue
            if self.loop.latency > 0.0:
                self._queue.append((reset.t + self.loop.latency, reset, bias, scale))
            else:
                self._deliver(reset, bias, scale)
        self.log.extend(out.log)

    def _write(self, topic: str, o: Odom) -> None:
        assert self.writer is not None
        self.writer.write_cdr(topic, odom_to_cdr(o), t_to_ns(o.t))


# ---------------------------------------------------------------------- smoothing (``smooth=True``)


class _Smoothing:
    """The smoother's part of a replay: epochs recorded in the forward pass, then the smoothed topics."""

    #: Share of the progress bar for the forward pass (the smoother takes a quarter of its time).
    FORWARD_SHARE = 0.8

    def __init__(
        self,
        fusion: FusionComponent,
        out: Path,
        recorder: Callable[[EpochRecord], None] | None,
        progress: Callable[[float], None] | None,
    ) -> None:
        from insgps_ros.smoother import SMOOTHED_TOPICS, EpochStore

        self.topics = SMOOTHED_TOPICS
        self.values = fusion.values
        self.progress = progress
        # Epochs spill next to the output bag. A restart or a position re-initialisation starts a
        # new segment (any other change of the filter between two records: rts_backward).
        counters = fusion.counters
        self.store = EpochStore(
            out.resolve().parent,
            segment=lambda: (fusion.loops, getattr(counters, "reinitialisations", 0)),
        )
        self.config: FilterConfig | None = None
        self.map: MapFrame | None = None

        def record(rec: EpochRecord) -> None:
            self.store(rec)
            self.config, self.map = fusion.config, fusion.map  # as at the epochs (a restart clears them)
            if recorder is not None:
                recorder(rec)

        fusion.recorder = record

    def forward_progress(self, fraction: float) -> None:
        if self.progress is not None:
            self.progress(self.FORWARD_SHARE * fraction)

    def _smoothing_progress(self, fraction: float) -> None:
        if self.progress is not None:
            self.progress(self.FORWARD_SHARE + (1.0 - self.FORWARD_SHARE) * fraction)

    def add_topics(self, w: BagWriter) -> None:
        for name, (msgtype, qos) in self.topics.items():
            w.add_topic(name, msgtype, qos)

    def run(self, w: BagWriter, bag: str | Path, summary: ReplaySummary) -> None:
        """Backward pass and IMU-rate pass into ``w`` (skipped if the forward pass was interrupted)."""
        from insgps_ros.smoother import smooth_into_bag

        t0 = time.perf_counter()
        try:
            if not summary.interrupted and self.config is not None and self.map is not None:
                smooth_into_bag(
                    w, bag, self.store, self.config, self.map, self.values, self._smoothing_progress
                )
        except KeyboardInterrupt:
            summary.interrupted = True
        finally:
            self.store.close()
            summary.smoothing_time = time.perf_counter() - t0


def read_odom_positions(bag: str | Path, topic: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (s) and positions (m) of an Odometry topic, for tests and reports."""
    from insgps_ros.graph.msgs import odom_from_msg

    t, p = [], []
    with BagReader(bag) as reader:
        for _, _, msg in reader.messages([topic]):
            o = odom_from_msg(msg)
            t.append(o.t)
            p.append(o.position)
    return np.array(t), np.array(p).reshape(-1, 3)
