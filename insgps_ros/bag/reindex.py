"""``insgps reindex BAG``: the MCAP summary and ``metadata.yaml`` of a bag whose writer did not finish it.

What ``ros2 bag reindex`` does for rosbag2, and ``mcap recover`` for one file:
an MCAP file without a readable summary (its writer was killed, or the file
was cut short) is read chunk by chunk up to its first damaged byte
(:func:`~insgps_ros.bag.scan.scan_mcap`), and its intact chunks are written
into a new file with their message indexes, a summary and a footer, which
then replaces it; ``metadata.yaml`` is written anew from the files. Files that
open whole are left as they are. What followed the first damaged byte is
dropped: no reader could read it.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from rosbags.rosbag2 import storage_mcap as _mcap
from ruamel.yaml import YAML

from insgps_ros.bag.common import BagError, one_line, typestore
from insgps_ros.bag.metadata import METADATA, TopicCount, write_metadata
from insgps_ros.bag.scan import MAGIC, ChunkScan, McapScan, ScanError, scan_mcap

__all__ = ["Reindexed", "reindex"]


@dataclass
class Reindexed:
    """What :func:`reindex` did to one MCAP file.

    Attributes
    ----------
    path : Path
        The file.
    rewritten : bool
        A new file with a summary replaced it (False: it was intact).
    messages : int
        Messages it holds now.
    start_ns, end_ns : int
        Log times of its first and last message, ns (0 if none).
    dropped_bytes : int
        Bytes of the old file that could not be read and are gone.
    reason : str
        Why the old file could not be read whole (``""`` if it could).
    """

    path: Path
    rewritten: bool
    messages: int
    start_ns: int
    end_ns: int
    dropped_bytes: int = 0
    reason: str = ""

    def line(self) -> str:
        """One line for the user."""
        span = f" ({(self.end_ns - self.start_ns) / 1e9:.1f} s)" if self.messages else ""
        if not self.rewritten:
            return f"{self.path}: intact, {self.messages:,} messages{span}; left as it is"
        dropped = (
            f"; {self.dropped_bytes:,} bytes after it could not be read and are dropped ({self.reason})"
            if self.dropped_bytes
            else ""
        )
        return f"{self.path}: summary rebuilt, {self.messages:,} messages{span} kept{dropped}"


def reindex(bag: str | Path) -> list[Reindexed]:
    """Rebuild the MCAP summary of the files of ``bag`` that lack one, and its ``metadata.yaml``.

    Parameters
    ----------
    bag : str or Path
        A rosbag2 directory (MCAP storage; with or without ``metadata.yaml``) or one ``.mcap`` file.

    Returns
    -------
    list of Reindexed
        One per MCAP file, in the bag's order.

    Raises
    ------
    BagError
        No such bag, no MCAP file in it, a file that is not MCAP of the ros2 profile, or one that
        cannot be written (one line).
    """
    path = Path(bag)
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    if path.is_dir():
        files = _bag_files(path)
    elif path.suffix == ".mcap":
        files = [path]
    else:
        raise BagError(f"{path}: not an MCAP bag (insgps reindex reads rosbag2 MCAP bags)")
    done: list[Reindexed] = []
    topics: list[TopicCount] = []
    for f in files:
        result, found = _reindex_file(f)
        done.append(result)
        topics.extend(found)
    if path.is_dir():
        digests = _old_digests(path)
        merged: dict[tuple[str, str], TopicCount] = {}
        for t in topics:
            old = merged.get((t.name, t.msgtype))
            count = t.count + (old.count if old is not None else 0)
            digest = digests.get((t.name, t.msgtype)) or _digest(t.msgtype)
            merged[(t.name, t.msgtype)] = TopicCount(t.name, t.msgtype, t.qos, digest, count)
        counted = [r for r in done if r.messages]
        start = min((r.start_ns for r in counted), default=0)
        end = max((r.end_ns for r in counted), default=0)
        try:
            write_metadata(path, [f.name for f in files], list(merged.values()), start, end, fsync=True)
        except OSError as exc:
            raise BagError(f"{path}: cannot write {METADATA}: {one_line(exc)}") from exc
    return done


def _bag_files(bag: Path) -> list[Path]:
    """The MCAP files of a bag directory: as its ``metadata.yaml`` names them, else every ``*.mcap``."""
    meta = bag / METADATA
    names: list[str] = []
    if meta.is_file():
        try:
            info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
            if str(info.get("storage_identifier", "mcap")) != "mcap":
                raise BagError(
                    f"{bag}: storage {info['storage_identifier']!r}: insgps reindex reads MCAP bags"
                )
            names = [Path(str(x)).name for x in info.get("relative_file_paths") or []]
        except BagError:
            raise
        except Exception:
            names = []  # unreadable metadata.yaml: written anew
    files = [bag / n for n in names if (bag / n).is_file() and n.endswith(".mcap")]
    if not files:
        files = sorted(bag.glob("*.mcap"))
    if not files:
        raise BagError(f"{bag}: no .mcap file: nothing to reindex")
    return files


def _old_digests(bag: Path) -> dict[tuple[str, str], str]:
    """Type hashes of the topics the old ``metadata.yaml`` names (MCAP channels do not keep them)."""
    try:
        info = YAML(typ="safe").load((bag / METADATA).read_text())["rosbag2_bagfile_information"]
        return {
            (str(t["topic_metadata"]["name"]), str(t["topic_metadata"]["type"])): str(
                t["topic_metadata"].get("type_description_hash") or ""
            )
            for t in info["topics_with_message_count"]
        }
    except Exception:
        return {}


def _digest(msgtype: str) -> str:
    ts = typestore()
    try:
        return str(ts.hash_rihs01(msgtype)) if msgtype in ts.types else ""
    except Exception:
        return ""


def _topics(channels: Iterable[_mcap.Channel], counts: dict[int, int]) -> list[TopicCount]:
    return [
        TopicCount(
            ch.topic, ch.schema, _mcap.get_qos(ch.metadata), "", counts.get(ch.id, 0), ch.message_encoding
        )
        for ch in channels
    ]


def _reindex_file(path: Path) -> tuple[Reindexed, list[TopicCount]]:
    intact = _mcap.McapReader(path)
    try:
        intact.open()
    except Exception:
        pass
    else:
        try:
            stats = intact.statistics
            assert stats is not None
            counts = dict(stats.channel_message_counts)
            n = int(stats.message_count)
            result = Reindexed(path, False, n, stats.start_time if n else 0, stats.end_time if n else 0)
            return result, _topics(intact.channels.values(), counts)
        finally:
            intact.close()
    try:
        scan = scan_mcap(path)
    except ScanError as exc:
        raise BagError(f"{path}: cannot be reindexed: {exc}") from None
    except OSError as exc:
        raise BagError(f"{path}: cannot be read: {one_line(exc)}") from exc
    tmp = path.with_name(path.name + ".reindex")
    try:
        with path.open("rb") as src, tmp.open("wb") as out:
            _rewrite(scan, src, out)
            out.flush()
            os.fsync(out.fileno())
        tmp.replace(path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise BagError(f"{path}: cannot write the reindexed file: {one_line(exc)}") from exc
    dropped = scan.size - scan.end if not scan.complete else 0
    result = Reindexed(
        path,
        True,
        scan.message_count,
        scan.start_ns,
        scan.end_ns,
        dropped,
        "" if scan.complete else scan.reason,
    )
    return result, _topics(scan.channels.values(), scan.counts)


def _record(out: BinaryIO, op: int, body: bytes) -> None:
    out.write(struct.pack("<BQ", op, len(body)))
    out.write(body)


def _string(s: str) -> bytes:
    data = s.encode()
    return struct.pack("<I", len(data)) + data


def _rewrite(scan: McapScan, src: BinaryIO, out: BinaryIO) -> None:
    """The intact chunks of ``src`` with their message indexes, then a summary and the footer (as rosbags)."""
    src.seek(0)
    out.write(src.read(scan.data_start))  # magic and header
    index_records: list[bytes] = []
    for chunk in scan.chunks:
        index_records.append(_copy_chunk(chunk, src, out))
    _record(out, 0x0F, struct.pack("<I", 0))  # DataEnd
    schema_start = out.tell()
    for s in scan.schemas.values():
        _record(out, 0x03, struct.pack("<H", s.id) + _string(s.name) + _string(s.encoding) + _string(s.data))
    channel_start = out.tell()
    schema_ids = {s.name: s.id for s in scan.schemas.values()}
    for ch in scan.channels.values():
        body = (
            struct.pack("<HH", ch.id, schema_ids[ch.schema])
            + _string(ch.topic)
            + _string(ch.message_encoding)
        )
        _record(out, 0x04, body + struct.pack("<I", len(ch.metadata)) + ch.metadata)
    chunk_start = out.tell()
    for body in index_records:
        _record(out, 0x08, body)
    statistics_start = out.tell()
    counts = scan.counts
    stats = BytesIO()
    stats.write(
        struct.pack(
            "<QHIIII", scan.message_count, len(scan.schemas), len(scan.channels), 0, 0, len(scan.chunks)
        )
    )
    stats.write(struct.pack("<QQ", scan.start_ns, scan.end_ns))
    stats.write(struct.pack("<I", 10 * len(counts)))
    for cid, n in sorted(counts.items()):
        stats.write(struct.pack("<HQ", cid, n))
    _record(out, 0x0B, stats.getvalue())
    offsets_start = out.tell()
    groups = [
        (0x03, schema_start, channel_start),
        (0x04, channel_start, chunk_start),
        (0x08, chunk_start, statistics_start),
        (0x0B, statistics_start, offsets_start),
    ]
    for op, a, b in groups:
        if b > a:
            _record(out, 0x0E, struct.pack("<BQQ", op, a, b - a))
    _record(out, 0x02, struct.pack("<QQI", schema_start, offsets_start, 0))
    out.write(MAGIC)


def _copy_chunk(chunk: ChunkScan, src: BinaryIO, out: BinaryIO) -> bytes:
    """Copy a Chunk record, write its MessageIndex records; its ChunkIndex record's body."""
    src.seek(chunk.offset)
    start = out.tell()
    out.write(_mcap.read_exact(src, chunk.length))
    end = out.tell()
    offsets: list[tuple[int, int]] = []
    for cid, entries in chunk.index.items():
        offsets.append((cid, out.tell()))
        body = struct.pack("<HI", cid, 16 * len(entries)) + b"".join(struct.pack("<QQ", *e) for e in entries)
        _record(out, 0x07, body)
    rec = BytesIO()
    rec.write(struct.pack("<QQQQI", chunk.start_ns, chunk.end_ns, start, end - start, 10 * len(offsets)))
    for cid, offset in offsets:
        rec.write(struct.pack("<HQ", cid, offset))
    rec.write(struct.pack("<Q", out.tell() - end))
    rec.write(_string(chunk.compression))
    rec.write(struct.pack("<QQ", chunk.compressed_size, chunk.uncompressed_size))
    return rec.getvalue()
