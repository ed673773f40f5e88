"""Write a rosbag2 directory (version 9, MCAP storage, CDR) message by message or a block at a time.

Written bags have the offered QoS profile of every topic recorded (the
``QOS_*`` profiles here, or any rosbags ``Qos``), so that they open in
Foxglove and play with ``ros2 bag play`` (Jazzy).
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import threading
import time
from contextlib import suppress
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter

from insgps_ros.bag.common import BagError, msg_types, one_line, typestore
from insgps_ros.bag.mcap_append import (
    CHUNK_SPAN_NS,
    MCAP_CHUNK_SIZE,
    ChunkBuffer,
    append_mcap,
    direct_mcap,
    mcap_block_dtype,
)
from insgps_ros.bag.message import BagMessage
from insgps_ros.bag.metadata import TopicCount, write_metadata
from insgps_ros.graph.cdr import MSG_TO_CDR

__all__ = [
    "CHUNK_SPAN_NS",
    "METADATA_PERIOD",
    "QOS_LATCHED",
    "QOS_RELIABLE",
    "QOS_SENSOR",
    "QOS_TF",
    "BagWriter",
]

#: rmw "infinite" duration (RMW_DURATION_INFINITE), as recorded by ``ros2 bag record``.
_INFINITE = QosTime(9223372036, 854775807)

#: Sensor-data QoS (rclpy ``qos_profile_sensor_data``): best effort, volatile, keep last 5.
QOS_SENSOR = Qos(
    QosHistory.KEEP_LAST,
    5,
    QosReliability.BEST_EFFORT,
    QosDurability.VOLATILE,
    _INFINITE,
    _INFINITE,
    QosLiveliness.AUTOMATIC,
    _INFINITE,
    False,
)
#: Reliable output QoS: reliable, volatile, keep last 10.
QOS_RELIABLE = QOS_SENSOR._replace(depth=10, reliability=QosReliability.RELIABLE)

#: Latched (``/datum``): reliable, transient local, keep last 1.
QOS_LATCHED = QOS_RELIABLE._replace(depth=1, durability=QosDurability.TRANSIENT_LOCAL)
#: ``/tf`` as tf2_ros's TransformBroadcaster offers it: reliable, volatile, keep last 100.
QOS_TF = QOS_RELIABLE._replace(depth=100)

#: ``metadata.yaml`` is written again as chunks close, at most this often (wall time), s.
METADATA_PERIOD = 1.0

_QOS_BY_NAME = {"sensor": QOS_SENSOR, "reliable": QOS_RELIABLE, "latched": QOS_LATCHED, "tf": QOS_TF}


#: The signals that end a run as Ctrl-C does while a bag is open (a clean close, exit 130).
_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


class _DeferSignals:
    """SIGINT (Ctrl-C), SIGTERM and SIGHUP close the bag cleanly, and never inside a record write.

    rosbags appends a message to its chunk buffer in several steps; a
    KeyboardInterrupt between them would leave a half-written record and an
    unreadable chunk. While ``active`` is set, a signal is remembered and
    raised by :meth:`release`. SIGINT goes to the handler that was there (Python's
    raises KeyboardInterrupt); SIGTERM and SIGHUP, when they would have ended
    the process (their default), raise KeyboardInterrupt too, so that the
    ``with BagWriter`` block closes the bag. A signal that is ignored (``nohup``)
    stays ignored. Installed only in the main thread.
    """

    def __init__(self) -> None:
        self.active = False
        self.pending: int | None = None
        self._previous: dict[int, Any] = {}
        self._installed = False

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in _SIGNALS:
            previous = signal.getsignal(sig)
            if callable(previous) or (sig != signal.SIGINT and previous in (signal.SIG_DFL, None)):
                self._previous[sig] = previous
                signal.signal(sig, self._handler)
        self._installed = True

    def uninstall(self) -> None:
        if self._installed:
            self._installed = False
            for sig, previous in self._previous.items():
                if signal.getsignal(sig) == self._handler:
                    signal.signal(sig, previous if previous is not None else signal.SIG_DFL)

    def _handler(self, signum: int, frame: Any) -> None:
        if self.active:
            if self.pending is None:
                self.pending = signum
        else:
            self._raise(signum, frame)

    def _raise(self, signum: int, frame: Any) -> None:
        previous = self._previous.get(signum)
        if callable(previous):
            previous(signum, frame)
        else:
            raise KeyboardInterrupt

    def release(self) -> None:
        self.active = False
        if self.pending is not None:
            signum, self.pending = self.pending, None
            self._raise(signum, None)


class BagWriter:
    """Write a rosbag2 directory (version 9, MCAP storage, CDR) message by message.

    Use as a context manager. The bag is closed (index, summary and
    ``metadata.yaml`` written) also when the ``with`` block ends with an
    exception or KeyboardInterrupt, so an interrupted run leaves a readable bag
    with every message written so far. SIGTERM and SIGHUP end the run as
    Ctrl-C does (:class:`_DeferSignals`).

    A bag whose process is killed (SIGKILL, a power cut with ``fsync``) is
    readable up to its last closed chunk: a chunk is closed (written to the
    file) once it spans ``chunk_span`` of log time (1 s) or holds 1 MiB, and
    by :meth:`sync` once it is older than the wall time given there;
    ``metadata.yaml`` is written at open and again as chunks close (at most
    every :data:`METADATA_PERIOD` s). Such a bag lacks the MCAP summary, which
    :class:`~insgps_ros.bag.BagReader` does without and ``insgps reindex`` writes.

    Parameters
    ----------
    path : str or Path
        Bag directory to create. Must not exist, unless ``overwrite``.
    compress : bool, optional
        zstd-compress the MCAP chunks (smaller, slower). Default False.
    overwrite : bool, optional
        Replace an existing bag at ``path``. Only a directory that holds
        nothing but ``metadata.yaml`` and ``*.mcap`` files is removed;
        anything else raises BagError.
    fsync : bool, optional
        Make every closed chunk and ``metadata.yaml`` durable (``os.fsync``), so that a
        power cut too loses only the open chunk. Default False (a SIGKILL loses only the
        open chunk anyway).
    chunk_span : float or None, optional
        Log time a chunk spans at most, s (default 1.0, :data:`CHUNK_SPAN_NS`); None: chunks
        are closed by size only (1 MiB), for a bag that is made again rather than salvaged
        (``insgps simulate``: fewer, larger chunks read faster).

    Attributes
    ----------
    path : Path
        Bag directory.
    typestore : rosbags.typesys.store.Typestore
        Typestore the messages are serialised with (:func:`typestore`).
    types : MsgTypes
        Message factory for :mod:`insgps_ros.graph.msgs` (:func:`msg_types`).

    Examples
    --------
    >>> with BagWriter("out_bag") as bag:                        # doctest: +SKIP
    ...     bag.add_topic("/imu/data", "sensor_msgs/msg/Imu", qos="sensor")
    ...     bag.write("/imu/data", imu_to_msg(bag.types, sample), stamp_ns)
    """

    def __init__(
        self,
        path: str | Path,
        *,
        compress: bool = False,
        overwrite: bool = False,
        fsync: bool = False,
        chunk_span: float | None = CHUNK_SPAN_NS / 1e9,
    ) -> None:
        self.path = Path(path)
        self._span_ns = 2**63 - 1 if chunk_span is None else int(chunk_span * 1e9)
        self._fsync = fsync
        self._metadata_at = -math.inf  # monotonic time metadata.yaml was last written
        self._chunk_seen: tuple[Any, float] | None = None  # (open chunk, when sync first saw it hold data)
        self.typestore = typestore()
        self.types = msg_types()
        self._compress = compress
        self._overwrite = overwrite
        self._writer: Writer | None = None
        self._mcap: McapWriter | None = None  # set when records can be appended directly
        self._conns: dict[str, tuple[Connection, Qos]] = {}
        # topic -> (connection, message class of the typestore, fast CDR encoder or None)
        self._targets: dict[str, tuple[Connection, type, Any]] = {}
        self._counts: dict[str, int] = {}
        self._signals = _DeferSignals()

    # -- lifecycle

    def open(self) -> BagWriter:
        """Create the bag directory and start writing (called by ``__enter__``)."""
        if self._writer is not None:
            raise BagError(f"{self.path}: bag writer already open")
        if self.path.exists() or self.path.is_symlink():
            if not self._overwrite:
                raise BagError(f"{self.path}: output exists already, not overwriting")
            self._remove_existing()
        try:
            writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            if self._compress:
                writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            writer.open()
        except Exception as exc:
            raise BagError(f"{self.path}: cannot create bag: {one_line(exc)}") from exc
        self._writer = writer
        self._mcap = direct_mcap(writer)
        storage = writer.storage
        if self._mcap is not None:
            inner = storage.close_chunk

            def close_chunk() -> None:
                inner()
                self._chunk_closed()

            storage.close_chunk = close_chunk  # type: ignore[method-assign]
        self._signals.install()
        try:
            self._write_metadata()
        except BagError:
            self.close()
            raise
        return self

    def _chunk_closed(self) -> None:
        """A chunk was closed: flush it to the file; refresh ``metadata.yaml`` (rate-limited)."""
        writer = self._writer
        if writer is None:  # (closing: rosbags writes the final metadata)
            return
        bio = writer.storage.bio
        bio.flush()
        if self._fsync:
            os.fsync(bio.fileno())
        if time.monotonic() - self._metadata_at >= METADATA_PERIOD:
            self._write_metadata()

    def _write_metadata(self) -> None:
        """``metadata.yaml`` of the messages written so far (in closed chunks and the open one)."""
        writer = self._writer
        assert writer is not None
        topics = [
            TopicCount(c.topic, c.msgtype, [qos], c.digest, writer.counts.get(c.id, 0))
            for c, qos in self._conns.values()
        ]
        name = writer.storage.path.name
        try:
            write_metadata(
                self.path, [name], topics, writer.min_timestamp, writer.max_timestamp, fsync=self._fsync
            )
        except OSError as exc:
            raise BagError(f"{self.path}: cannot write metadata.yaml: {one_line(exc)}") from exc
        self._metadata_at = time.monotonic()

    def sync(self, max_age: float) -> None:
        """Close the open chunk if it has held messages for ``max_age`` s of wall time or more.

        For a recorder: called every few tens of ms, it bounds what a kill loses to
        about ``max_age`` s of messages, however slowly they come.

        Parameters
        ----------
        max_age : float
            Wall time, s, from when this method first saw the chunk hold data.
        """
        storage = self._mcap
        if storage is None or self._writer is None:
            return
        chunk = storage.chunk
        if not chunk.msgs:
            self._chunk_seen = None
            return
        now = time.monotonic()
        if self._chunk_seen is None or self._chunk_seen[0] is not chunk:
            self._chunk_seen = (chunk, now)
        elif now - self._chunk_seen[1] >= max_age:
            self._chunk_seen = None
            signals = self._signals
            signals.active = True
            try:
                storage.close_chunk()
            finally:
                signals.active = False
                if signals.pending is not None:
                    signals.release()

    def _remove_existing(self) -> None:
        p = self.path
        if not p.is_dir() or p.is_symlink():
            raise BagError(f"{p}: exists and is not a bag directory, not overwriting")
        ours = ("metadata.yaml", "metadata.yaml.tmp")  # (.tmp: left by a kill while it was replaced)
        if any(not (x.is_file() and (x.name in ours or x.suffix == ".mcap")) for x in p.iterdir()):
            raise BagError(f"{p}: exists and holds files other than a bag, not overwriting")
        shutil.rmtree(p)

    def close(self) -> None:
        """Finish the bag: write the MCAP summary and ``metadata.yaml``. Idempotent."""
        writer, self._writer = self._writer, None
        self._mcap = None
        if writer is None:
            return
        self._signals.active = True
        try:
            writer.close()
        except Exception as exc:
            with suppress(Exception):
                writer.abort()
            raise BagError(f"{self.path}: could not finish bag: {one_line(exc)}") from exc
        finally:
            self._signals.uninstall()
            self._signals.release()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool:
        if exc_type is None:
            self.close()
        else:
            # Keep the original exception; the bag is finished as far as possible.
            with suppress(Exception):
                self.close()
        return False

    # -- topics and messages

    def add_topic(self, name: str, msgtype: str, qos: str | Qos = "sensor") -> None:
        """Register a topic before writing to it.

        Parameters
        ----------
        name : str
            Topic name, e.g. ``/imu/data``.
        msgtype : str
            ROS 2 type name, e.g. ``sensor_msgs/msg/Imu``.
        qos : {"sensor", "reliable", "latched", "tf"} or rosbags.interfaces.Qos, optional
            Offered QoS profile recorded in the metadata, which ``ros2 bag play``
            publishes with: ``"sensor"`` = best effort, volatile, keep last 5
            (sensor inputs); ``"reliable"`` = reliable, volatile, keep last 10
            (outputs); ``"latched"`` = reliable, transient local, keep last 1
            (``/datum``); ``"tf"`` = reliable, volatile, keep last 100 (``/tf``).
            Default ``"sensor"``.

        Raises
        ------
        BagError
            Unknown message type or QoS name, or the topic was added before
            with another type or QoS (adding it again identically is a no-op).
        """
        if isinstance(qos, str):
            if qos not in _QOS_BY_NAME:
                raise BagError(f"unknown QoS {qos!r} for {name}; use one of {', '.join(_QOS_BY_NAME)}")
            qos = _QOS_BY_NAME[qos]
        if name in self._conns:
            conn, old_qos = self._conns[name]
            if conn.msgtype == msgtype and old_qos == qos:
                return
            raise BagError(f"topic {name} already added as {conn.msgtype} with other QoS or type")
        if msgtype not in self.typestore.types:
            raise BagError(f"unknown message type {msgtype!r} for topic {name}")
        writer = self._require_open()
        conn = writer.add_connection(name, msgtype, typestore=self.typestore, offered_qos_profiles=[qos])
        self._conns[name] = (conn, qos)
        self._targets[name] = (conn, self.typestore.types[msgtype], MSG_TO_CDR.get(msgtype))
        self._counts[name] = 0

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialise (CDR) and append one message.

        A :class:`BagMessage` read from a bag and not decoded is copied as its
        raw bytes. ``sensor_msgs/Imu``, ``sensor_msgs/NavSatFix`` and
        ``nav_msgs/Odometry`` messages of the typestore are serialised by the
        encoders of :mod:`insgps_ros.graph.cdr` (same bytes, several times
        faster); any other message by rosbags.

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_topic`.
        msg : object
            Message of the topic's type, built from :attr:`typestore` classes
            (e.g. with the :mod:`insgps_ros.graph.msgs` converters and
            :attr:`types`), or a :class:`BagMessage`.
        stamp_ns : int
            Log time, ns (normally the header stamp).

        Raises
        ------
        BagError
            Unknown topic, wrong message type, or a message that does not serialise.
        """
        conn, cls, encode = self._target(topic)
        got = getattr(msg, "__msgtype__", conn.msgtype)
        if got != conn.msgtype:
            raise BagError(f"topic {topic} has type {conn.msgtype}, got a {got} message")
        data = None
        if type(msg) is BagMessage:
            data = msg.__cdr__
            if data is None:
                msg = msg._message()
        if data is None and encode is not None and type(msg) is cls:
            try:
                data = encode(msg)
            except Exception:  # e.g. a field of the wrong type: rosbags' serialiser explains
                data = None
        if data is None:
            try:
                data = self.typestore.serialize_cdr(msg, conn.msgtype)
            except Exception as exc:
                raise BagError(f"cannot serialise {conn.msgtype} for {topic}: {one_line(exc)}") from exc
        self._append(topic, conn, int(stamp_ns), data)

    def write_cdr(self, topic: str, data: bytes | memoryview, stamp_ns: int) -> None:
        """Append one message given as its CDR bytes (e.g. :func:`~insgps_ros.graph.cdr.odom_to_cdr`).

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_topic`.
        data : bytes
            CDR serialisation of a message of the topic's type, with its
            4-byte encapsulation header. Not checked beyond that header.
        stamp_ns : int
            Log time, ns.

        Raises
        ------
        BagError
            Unknown topic, or ``data`` without a CDR encapsulation header.
        """
        conn = self._target(topic)[0]
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise BagError(f"topic {topic}: not CDR data (no encapsulation header)")
        self._append(topic, conn, int(stamp_ns), data)

    def write_block(self, topic: str, stamps_ns: ArrayLike, records: NDArray) -> None:
        """Append many messages of one length at once: the CDR records are the rows of a uint8 array.

        The same bag as :meth:`write_cdr` per message (checked by the tests),
        with the MCAP record headers made in one numpy call and the block
        written in one piece (the offline host writes its IMU-rate outputs so).

        Parameters
        ----------
        topic : str
            A topic registered with :meth:`add_topic`.
        stamps_ns : array_like of int, shape (N,)
            Log times, ns.
        records : ndarray of uint8, shape (N, L)
            One CDR record (with its encapsulation header) per row.

        Raises
        ------
        BagError
            Unknown topic, or records without a CDR encapsulation header.
        """
        conn = self._target(topic)[0]
        records = np.asarray(records, np.uint8)
        ns = np.asarray(stamps_ns, np.int64).reshape(-1)
        n = len(ns)
        if n == 0:
            return
        if records.ndim != 2 or len(records) != n or records.shape[1] < 4:
            raise BagError(f"topic {topic}: records must be an (N, L) uint8 array for N stamps")
        if np.any(records[:, 0] != 0) or np.any(records[:, 1] > 1):
            raise BagError(f"topic {topic}: not CDR data (no encapsulation header)")
        writer = self._require_open()
        storage = self._mcap
        if storage is None or "write" in writer.__dict__:
            for k in range(n):
                self._append(topic, conn, int(ns[k]), records[k].tobytes())
            return
        size = records.shape[1]
        rec = np.empty(n, mcap_block_dtype(size))
        rec["op"] = 0x05
        rec["len"] = 22 + size
        rec["cid"] = conn.id
        rec["seq"] = 0
        rec["log"] = ns
        rec["pub"] = ns
        rec["data"] = records.view(f"V{size}").reshape(n)
        signals = self._signals
        signals.active = True
        try:
            chunk = storage.chunk
            bio = chunk.bio
            start = bio.tell()
            stride = 31 + size
            ns_list = ns.tolist()
            if isinstance(bio, ChunkBuffer):  # (then mcap_append's chunk closer, which takes arrays)
                index = np.empty((n, 2), "<u8")
                index[:, 0] = ns
                index[:, 1] = np.arange(start, start + n * stride, stride)
                chunk.msgs[conn.id].append(index)
            else:
                chunk.msgs[conn.id].extend(
                    zip(ns_list, range(start, start + n * stride, stride), strict=True)
                )
            if isinstance(bio, ChunkBuffer):
                bio.write_array(rec)
            else:
                bio.write(rec.tobytes())
            lo, hi = min(ns_list), max(ns_list)
            chunk.message_start_time = min(chunk.message_start_time, lo)
            chunk.message_end_time = max(chunk.message_end_time, hi)
            storage.message_start_time = min(storage.message_start_time, lo)
            storage.message_end_time = max(storage.message_end_time, hi)
            storage.channel_stats[conn.id] += n
            writer.counts[conn.id] += n
            writer.min_timestamp = min(writer.min_timestamp, lo)
            writer.max_timestamp = max(writer.max_timestamp, hi)
            if (
                bio.tell() > MCAP_CHUNK_SIZE
                or chunk.message_end_time - chunk.message_start_time >= self._span_ns
            ):
                storage.close_chunk()
        finally:
            signals.active = False
            if signals.pending is not None:
                signals.release()
        self._counts[topic] += n

    def _target(self, topic: str) -> tuple[Connection, type, Any]:
        try:
            return self._targets[topic]
        except KeyError:
            self._require_open()
            raise BagError(f"topic {topic} was not added to {self.path}") from None

    def _append(self, topic: str, conn: Connection, stamp_ns: int, data: bytes | memoryview) -> None:
        writer = self._require_open()
        signals = self._signals
        signals.active = True
        try:
            # (a write method patched onto the rosbags writer, by instrumentation say, is honoured)
            if self._mcap is not None and "write" not in writer.__dict__:
                append_mcap(writer, self._mcap, conn.id, stamp_ns, data, self._span_ns)
            else:
                writer.write(conn, stamp_ns, data)
        finally:
            signals.active = False
            if signals.pending is not None:
                signals.release()
        self._counts[topic] += 1

    def message_count(self, topic: str | None = None) -> int:
        """Messages written so far to ``topic`` (all topics if None)."""
        if topic is None:
            return sum(self._counts.values())
        return self._counts.get(topic, 0)

    def _require_open(self) -> Writer:
        if self._writer is None:
            raise BagError(f"{self.path}: bag writer is not open")
        return self._writer
