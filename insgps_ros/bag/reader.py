"""Read a rosbag2 bag (MCAP or SQLite3 storage, CDR) message by message or a block at a time."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import ClassVar

from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinitionFormat, Qos
from rosbags.rosbag2 import Reader
from rosbags.rosbag2 import storage_mcap as _mcap
from rosbags.rosbag2.reader import DirectoryReader
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from insgps_ros.bag.blocks import RecordBlock, chunk_blocks, grouped_blocks, single_mcap
from insgps_ros.bag.common import BagError, one_line, typestore
from insgps_ros.bag.message import BagMessage
from insgps_ros.bag.scan import McapScan, ScanError, scan_mcap

__all__ = ["BagReader"]


class _McapReader(_mcap.McapReader):
    """rosbags' MCAP reader that reads a file without a (readable) summary from its data section.

    When rosbags' own opening fails (no footer: the writer was killed; a file cut
    short, even in its summary; a damaged summary), the data section is read up to
    its first damaged byte (:func:`~insgps_ros.bag.scan.scan_mcap`) and the intact
    chunks are read in place. :attr:`damage` then says what was found.
    """

    damage: McapScan | None = None

    def _open(self) -> None:
        try:
            super()._open()
        except Exception as exc:
            assert self.bio is not None
            try:
                scan = scan_mcap(self.path, self.bio)
            except ScanError:
                raise exc from None
            self._from_scan(scan)

    def _from_scan(self, scan: McapScan) -> None:
        self.damage = scan
        self.data_end = scan.end
        self.schemas = dict(scan.schemas)
        self.channels = dict(scan.channels)
        self.chunks = [c.info() for c in scan.chunks]
        counts = scan.counts
        by_name = {s.name: s for s in self.schemas.values()}
        self.connections = [
            Connection(
                cid,
                ch.topic,
                ch.schema,
                _mcap.get_msgdef(by_name.get(ch.schema)),
                "",
                counts.get(cid, 0),
                ConnectionExtRosbag2(ch.message_encoding, _mcap.get_qos(ch.metadata)),
                self,
            )
            for cid, ch in self.channels.items()
        ]
        n = scan.message_count
        self.statistics = _mcap.Statistics(
            n,
            len(self.schemas),
            len(self.channels),
            0,
            0,
            len(self.chunks),
            scan.start_ns,
            scan.end_ns,
            counts,
        )
        self.metadata = self.metadata._replace(
            duration=scan.end_ns - scan.start_ns + 1 if n else 0,
            start_time=scan.start_ns if n else _mcap.MAXSIZE,
            end_time=scan.end_ns + 1 if n else 0,
            message_count=n,
        )


class _DirectoryReader(DirectoryReader):
    """rosbags' directory reader over :class:`_McapReader`; a damaged file's topics and counts are its own.

    ``metadata.yaml`` of a bag whose writer was killed is out of date (it was written
    as the chunks closed); the topics, counts and times are then those of the files.
    :attr:`expected` keeps what ``metadata.yaml`` said: the message count and end
    time (ns) the bag had when it was last written.
    """

    STORAGE_PLUGINS: ClassVar = {"mcap": _McapReader, "sqlite3": Sqlite3Reader}
    expected: tuple[int, int] | None = None

    def open(self) -> None:
        super().open()
        if not any(getattr(s, "damage", None) is not None for s in self.storages):
            return
        self.expected = (int(self.metadata.message_count), int(self.metadata.end_time))
        digests = {(c.topic, c.msgtype): c.digest for c in self.connections}
        merged: list[tuple[Connection, int]] = []  # (first connection of a topic, type and QoS; count)
        for storage in self.storages:
            for c in storage.connections:
                k = next(
                    (
                        k
                        for k, (o, _) in enumerate(merged)
                        if (o.topic, o.msgtype, o.ext) == (c.topic, c.msgtype, c.ext)
                    ),
                    -1,
                )
                if k < 0:
                    merged.append((c, int(c.msgcount)))
                else:
                    merged[k] = (merged[k][0], merged[k][1] + int(c.msgcount))
        self.connections = [
            Connection(
                k + 1, c.topic, c.msgtype, c.msgdef, digests.get((c.topic, c.msgtype), ""), n, c.ext, self
            )
            for k, (c, n) in enumerate(merged)
        ]
        n = sum(count for _, count in merged)
        meta = [s.metadata for s in self.storages if s.metadata.message_count]
        start = min((m.start_time for m in meta), default=_mcap.MAXSIZE)
        end = max((m.end_time for m in meta), default=0)
        self.metadata = self.metadata._replace(
            message_count=n,
            start_time=start if n else _mcap.MAXSIZE,
            end_time=end if n else 0,
            duration=end - start if n else 0,
        )


class _Reader(Reader):
    """rosbags' reader over :class:`_DirectoryReader` and :class:`_McapReader`."""

    STORAGE_PLUGINS: ClassVar = {"dir": _DirectoryReader, ".mcap": _McapReader, ".db3": Sqlite3Reader}


class BagReader:
    """Read a rosbag2 bag message by message, in log-time order.

    Opens on construction; use as a context manager (or call :meth:`close`).

    Parameters
    ----------
    path : str or Path
        rosbag2 directory (with ``metadata.yaml``; MCAP or SQLite3 storage,
        optionally zstd-compressed) or a single ``.mcap`` / ``.db3`` file.

    Raises
    ------
    BagError
        Missing path, a directory that is not a bag, unreadable metadata, or a
        truncated/corrupt storage file. A truncated MCAP file (no footer) is
        is read up to its first damaged byte (its intact chunks), and
        :attr:`damage` says what was lost.

    Attributes
    ----------
    path : Path
        Bag path.
    typestore : rosbags.typesys.store.Typestore
        Typestore messages are deserialised with (the shared Jazzy one; a
        private copy extended from the bag's embedded definitions when the
        bag holds types Jazzy does not know).
    damage : str or None
        One line saying what of the bag is unreadable and what that lost
        (messages and seconds, as far as the bag tells), when its MCAP file
        has no readable summary (a killed writer, a truncated copy) or the
        directory has no ``metadata.yaml``; None for an intact bag.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        p = self.path
        if not p.exists():
            raise BagError(f"{p}: no such file or directory")
        notes = []
        target = p
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            files = sorted(p.glob("*.mcap"))
            if len(files) != 1:
                raise BagError(f"{p}: not a rosbag2 bag (no metadata.yaml)")
            target = files[0]
            notes.append("no metadata.yaml")
        try:
            reader = _open(target)
        except Exception as exc:
            files = sorted(p.glob("*.mcap")) if target is p and p.is_dir() else []
            if len(files) != 1:
                raise BagError(f"{p}: unreadable bag: {one_line(exc)}") from exc
            try:  # an unreadable metadata.yaml: the one MCAP file as it is
                reader = _open(files[0])
            except Exception:
                raise BagError(f"{p}: unreadable bag: {one_line(exc)}") from exc
            notes.append(f"metadata.yaml unreadable ({one_line(exc, 120)})")
        self._reader: Reader | None = reader
        self.typestore = typestore()
        self.damage = _damage(p, reader, notes)
        self._ensure_types()

    def _ensure_types(self) -> None:
        """Register message types the bag embeds but Jazzy lacks (private typestore)."""
        missing = [c for c in self._conns() if c.msgtype not in self.typestore.types]
        if not missing:
            return
        ts = get_typestore(Stores.ROS2_JAZZY)
        for c in missing:
            try:
                if c.msgdef.format == MessageDefinitionFormat.MSG:
                    ts.register(get_types_from_msg(c.msgdef.data, c.msgtype))
                elif c.msgdef.format == MessageDefinitionFormat.IDL:
                    sep = "=" * 80 + "\n"
                    for part in c.msgdef.data.split(sep):
                        if part.startswith("IDL: "):
                            part = part.split("\n", 1)[1]
                        if part.strip():
                            ts.register(get_types_from_idl(part))
            except Exception:
                continue  # reported by messages() when the topic is read
        self.typestore = ts

    # -- lifecycle

    def close(self) -> None:
        """Close the bag. Idempotent."""
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> bool:
        self.close()
        return False

    def _open_reader(self) -> Reader:
        if self._reader is None:
            raise BagError(f"{self.path}: bag reader is closed")
        return self._reader

    def _conns(self) -> list[Connection]:
        return self._open_reader().connections

    # -- metadata

    def topics(self) -> dict[str, str]:
        """Topic name -> ROS 2 type name (e.g. ``sensor_msgs/msg/Imu``)."""
        out: dict[str, str] = {}
        for c in self._conns():
            out.setdefault(c.topic, c.msgtype)
        return out

    def require_topic(self, name: str) -> str:
        """Type of topic ``name``; BagError naming the topics present if it is absent."""
        topics = self.topics()
        if name not in topics:
            present = ", ".join(sorted(topics)) or "none"
            damage = f"; {self.damage}" if self.damage else ""
            raise BagError(f"{self.path}: no topic {name} (topics: {present}){damage}")
        return topics[name]

    def offered_qos(self, topic: str) -> list[Qos]:
        """The QoS profiles the recorded publishers of ``topic`` offered (rosbag2 ``offered_qos_profiles``).

        Empty when the recorder stored none (e.g. bags converted from ROS 1).

        Raises
        ------
        BagError
            Topic not in the bag.
        """
        self.require_topic(topic)
        out: list[Qos] = []
        for c in self._conns():
            if c.topic == topic:
                out.extend(getattr(c.ext, "offered_qos_profiles", None) or [])
        return out

    def message_count(self, topic: str | None = None) -> int:
        """Number of messages of ``topic`` (all topics if None), from the metadata.

        Raises
        ------
        BagError
            Topic not in the bag.
        """
        if topic is None:
            return int(self._open_reader().message_count)
        self.require_topic(topic)
        return sum(int(c.msgcount) for c in self._conns() if c.topic == topic)

    @property
    def start_ns(self) -> int:
        """Log time of the first message, ns (0 for an empty bag)."""
        r = self._open_reader()
        return int(r.start_time) if r.message_count else 0

    @property
    def end_ns(self) -> int:
        """Log time of the last message, ns (0 for an empty bag)."""
        r = self._open_reader()
        return int(r.end_time) - 1 if r.message_count else 0

    # -- messages

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, BagMessage]]:
        """Yield ``(topic, stamp_ns, msg)`` in log-time order; ``msg`` deserialises (CDR) on first use.

        Parameters
        ----------
        topics : iterable of str, optional
            Topics to read; all if None. Every one must be in the bag.

        Yields
        ------
        topic : str
            Topic name.
        stamp_ns : int
            Log (receive/record) time, ns. The measurement time is the header stamp.
        msg : BagMessage
            The message: attribute access like rosbags and rclpy messages,
            deserialised only when first used (see :class:`BagMessage`).

        Raises
        ------
        BagError
            Unknown topic (before anything is yielded), or corrupt data met
            while reading (messages before it have been yielded). A message
            whose CDR bytes are corrupt raises BagError when it is decoded.
        """
        reader = self._open_reader()
        if topics is None:
            conns = list(reader.connections)
        else:
            wanted = set(topics)
            for name in sorted(wanted):
                self.require_topic(name)
            conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:
            return iter(())
        for c in conns:
            if c.msgtype not in self.typestore.types:
                raise BagError(f"{self.path}: topic {c.topic} has unknown message type {c.msgtype}")
        return _Messages(self._iter(reader, conns), reader, conns)

    def raw_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """:meth:`messages` as ``(topic, stamp_ns, cdr_bytes)``: no message objects (the offline host's loop).

        Raises
        ------
        BagError
            As :meth:`messages`.
        """
        it = self.messages(topics)
        if not isinstance(it, _Messages):
            return
        with self._corrupt_data():
            for conn, stamp_ns, data in it.reader.messages(connections=it.conns):
                yield conn.topic, stamp_ns, data

    def record_blocks(self, topics: Iterable[str] | None = None) -> Iterator[RecordBlock]:
        """:meth:`raw_messages` a block of consecutive messages at a time (:class:`RecordBlock`).

        From a one-file MCAP bag whose chunks do not overlap in time (what
        ``ros2 bag record`` and :class:`BagWriter` write) a block is a chunk,
        decompressed and indexed in one pass, without an object per message;
        from any other bag, a thousand messages of :meth:`raw_messages`. The
        messages and their order are those of :meth:`raw_messages`.

        Raises
        ------
        BagError
            As :meth:`messages`.
        """
        it = self.messages(topics)
        if not isinstance(it, _Messages):
            return
        storage = single_mcap(it.reader)
        if storage is None:
            yield from grouped_blocks(self.raw_messages(topics))
            return
        with self._corrupt_data():
            yield from chunk_blocks(storage, {c.topic for c in it.conns})

    @contextmanager
    def _corrupt_data(self) -> Iterator[None]:
        """Any error reading the messages (but a BagError) as one BagError line: corrupt bag data."""
        try:
            yield
        except BagError as exc:
            if str(exc).startswith(f"{self.path}:"):
                raise
            raise BagError(f"{self.path}: corrupt bag data: {one_line(exc)}") from exc
        except Exception as exc:
            raise BagError(f"{self.path}: corrupt bag data: {one_line(exc)}") from exc

    def _iter(self, reader: Reader, conns: list[Connection]) -> Iterator[tuple[str, int, BagMessage]]:
        ts, path = self.typestore, self.path
        with self._corrupt_data():
            for conn, stamp_ns, data in reader.messages(connections=conns):
                yield conn.topic, stamp_ns, BagMessage(conn.msgtype, data, ts, path)


def _open(path: Path) -> Reader:
    reader = _Reader(path)
    reader.open()
    return reader


def _damage(path: Path, reader: Reader, notes: list[str]) -> str | None:
    """:attr:`BagReader.damage` of an open reader."""
    storage = reader.storage
    storages = getattr(storage, "storages", None) or [storage]
    scans = [s.damage for s in storages if getattr(s, "damage", None) is not None]
    if not scans and not notes:
        return None
    parts = list(notes)
    for scan in scans:
        unread = scan.size - scan.end
        if scan.complete:
            parts.append(f"{scan.path.name} has no MCAP summary, all its messages are readable")
        else:
            tail = f", {unread:,} bytes unreadable" if unread else ""
            parts.append(f"{scan.path.name} is incomplete: {scan.reason}{tail}")
    n = int(reader.message_count)
    end_ns = int(reader.end_time) - 1 if n else 0
    expected = getattr(storage, "expected", None)
    lost = sum(s.lost_messages for s in scans)
    lost_end = max((s.lost_end_ns for s in scans), default=0)
    if expected is not None and expected[0] > 0:
        lost = max(lost, expected[0] - n)
        lost_end = max(lost_end, expected[1] - 1)
    read = f"{n:,} messages readable" + (f" up to log time {end_ns / 1e9:.3f} s" if n else "")
    if all(s.complete for s in scans):
        loss = "nothing lost"
    elif lost or lost_end > end_ns:
        seconds = max(lost_end - end_ns, 0) / 1e9 if lost_end else None
        loss = f"lost: at least {lost:,} messages" + (f" and {seconds:.1f} s" if seconds is not None else "")
    else:
        loss = "how many messages were lost is unknown"
    fix = f"`insgps reindex {path}` rewrites the summary and metadata.yaml"
    return f"{path}: {'; '.join(parts)}; {read}; {loss}; {fix}"


class _Messages:
    """The iterator :meth:`BagReader.messages` returns, with the reader and connections behind it."""

    def __init__(
        self, it: Iterator[tuple[str, int, BagMessage]], reader: Reader, conns: list[Connection]
    ) -> None:
        self.it, self.reader, self.conns = it, reader, conns

    def __iter__(self) -> Iterator[tuple[str, int, BagMessage]]:
        return self.it

    def __next__(self) -> tuple[str, int, BagMessage]:
        return next(self.it)
