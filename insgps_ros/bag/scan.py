"""What is readable of an MCAP file without its summary: its data section read record by record.

A writer killed before it closed its bag (SIGKILL, a power cut) leaves an MCAP
file without summary and footer, and maybe a chunk cut short; a copy cut short
loses its end. :func:`scan_mcap` reads such a file from the start, chunk by
chunk, up to the first damaged byte (a record cut short, an unknown opcode, a
chunk that does not decompress or whose records do not add up), and returns
what it found: the schemas, channels and intact chunks (as rosbags'
:class:`~rosbags.rosbag2.storage_mcap.ChunkInfo`, so that rosbags' reader reads
them), the message counts, and what is known of what was lost.

:class:`~insgps_ros.bag.BagReader` reads a damaged file so (the intact chunks
in place), and ``insgps reindex`` (:mod:`insgps_ros.bag.reindex`) writes them
into a new file with a summary.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from rosbags.rosbag2 import storage_mcap as _mcap

__all__ = ["MAGIC", "ChunkScan", "McapScan", "scan_mcap"]

#: The MCAP magic, at the start and at the end of a file.
MAGIC = b"\x89MCAP0\r\n"
#: Opcodes of the records of an MCAP data section (and of a summary, which ends the scan).
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_INDEX = 1, 2, 3, 4, 5, 6, 7
_OP_DATA_END = 0x0F
_SUMMARY_OPS = {_OP_FOOTER, 0x08, 0x0A, 0x0B, 0x0D, 0x0E}
_KNOWN_OPS = set(range(0x01, 0x10))
_RECORD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")
_MESSAGE_HEAD = struct.Struct("<HIQQ")


@dataclass
class ChunkScan:
    """One intact chunk: where it is, its time range and messages per channel.

    Attributes
    ----------
    offset, length : int
        Offset of the Chunk record in the file and its length with opcode and length field.
    start_ns, end_ns : int
        Log times of its first and last message, ns (as its header says).
    compression : str
        ``""``, ``"zstd"`` or ``"lz4"``.
    compressed_size, uncompressed_size : int
        Sizes of its records, bytes.
    counts : dict of int to int
        Messages per channel id.
    index : dict of int to list of (int, int)
        Per channel, ``(log time ns, offset in the chunk's records)`` of every message (its MessageIndex).
    index_offsets : dict of int to int
        File offsets of the MessageIndex records that follow the chunk, when they are intact and
        agree with ``counts``; empty otherwise.
    index_length : int
        Bytes of those MessageIndex records.
    """

    offset: int
    length: int
    start_ns: int
    end_ns: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    counts: dict[int, int] = field(default_factory=dict)
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    index_offsets: dict[int, int] = field(default_factory=dict)
    index_length: int = 0

    def info(self) -> _mcap.ChunkInfo:
        """As rosbags' reader holds a chunk of the summary."""
        return _mcap.ChunkInfo(
            self.start_ns,
            self.end_ns,
            self.offset,
            self.length,
            dict(self.index_offsets),
            self.index_length,
            self.compression,
            self.compressed_size,
            self.uncompressed_size,
            dict(self.counts),
        )


@dataclass
class McapScan:
    """What :func:`scan_mcap` found in an MCAP file.

    Attributes
    ----------
    path : Path
        The file.
    size : int
        Its size, bytes.
    data_start : int
        Offset of the first record after the header.
    end : int
        Offset after the last intact record of the data section: what follows is unreadable
        (or is the DataEnd record and the summary, when ``complete``).
    complete : bool
        The data section ends with its DataEnd record: nothing in it was lost (the summary
        may still be missing or damaged).
    reason : str
        Why the scan stopped before the DataEnd record (``""`` when ``complete``).
    schemas, channels : dict
        rosbags' ``Schema`` and ``Channel`` records by id.
    chunks : list of ChunkScan
        The intact chunks, in file order.
    lost_messages : int
        Complete Message records seen in the damaged chunk (a lower bound of the messages lost).
    lost_end_ns : int
        Latest log time the damaged chunk's header names, ns (0 if none could be read).
    """

    path: Path
    size: int
    data_start: int
    end: int
    complete: bool
    reason: str
    schemas: dict[int, _mcap.Schema] = field(default_factory=dict)
    channels: dict[int, _mcap.Channel] = field(default_factory=dict)
    chunks: list[ChunkScan] = field(default_factory=list)
    lost_messages: int = 0
    lost_end_ns: int = 0

    @property
    def counts(self) -> dict[int, int]:
        """Messages per channel id in the intact chunks."""
        out: dict[int, int] = dict.fromkeys(self.channels, 0)
        for c in self.chunks:
            for cid, n in c.counts.items():
                out[cid] = out.get(cid, 0) + n
        return out

    @property
    def message_count(self) -> int:
        """Messages in the intact chunks."""
        return sum(sum(c.counts.values()) for c in self.chunks)

    @property
    def start_ns(self) -> int:
        """Log time of the first readable message, ns (0 if none)."""
        starts = [c.start_ns for c in self.chunks if c.counts]
        return min(starts) if starts else 0

    @property
    def end_ns(self) -> int:
        """Log time of the last readable message, ns (0 if none)."""
        ends = [c.end_ns for c in self.chunks if c.counts]
        return max(ends) if ends else 0


class ScanError(Exception):
    """Not an MCAP file of the ros2 profile at all (no readable header): nothing to salvage."""


def scan_mcap(path: str | Path, bio: BinaryIO | None = None) -> McapScan:
    """Read an MCAP file's data section up to its DataEnd record or its first damaged byte.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file.
    bio : binary file, optional
        The file already open (it is read from its start; not closed).

    Returns
    -------
    McapScan

    Raises
    ------
    ScanError
        No MCAP magic or no ros2 header: not a file to salvage.
    OSError
        The file cannot be read.
    """
    path = Path(path)
    own = bio is None
    f: BinaryIO = path.open("rb") if bio is None else bio
    try:
        f.seek(0, 2)
        size = f.tell()
        f.seek(0)
        return _scan(path, f, size)
    finally:
        if own:
            f.close()


def _scan(path: Path, f: BinaryIO, size: int) -> McapScan:
    if f.read(8) != MAGIC:
        raise ScanError("no MCAP magic")
    head = f.read(9)
    if len(head) != 9 or head[0] != _OP_HEADER:
        raise ScanError("no MCAP header record")
    (length,) = struct.unpack_from("<Q", head, 1)
    if length > size:
        raise ScanError("MCAP header record cut short")
    try:
        profile = _mcap.read_string(BytesIO(f.read(length)))
    except Exception as exc:
        raise ScanError(f"unreadable MCAP header record: {exc}") from None
    if profile != "ros2":
        raise ScanError(f"MCAP profile {profile!r}, not ros2")
    pos = 17 + length
    scan = McapScan(path, size, pos, pos, False, "")
    last: ChunkScan | None = None
    while True:
        if pos == size:
            scan.reason = "its writer did not finish it (no MCAP data end record, summary or footer)"
            break
        f.seek(pos)
        head = f.read(9)
        if len(head) < 9:
            scan.reason = f"a record cut short at byte {pos}"
            break
        op, length = _RECORD.unpack(head)
        if op == _OP_DATA_END:
            scan.complete = True
            break
        if op not in _KNOWN_OPS or op in _SUMMARY_OPS or op == _OP_HEADER:
            scan.reason = f"an invalid record (opcode 0x{op:02x}) at byte {pos}"
            break
        if length > size - pos - 9:
            kind = "chunk" if op == _OP_CHUNK else "record"
            scan.reason = f"a {kind} cut short at byte {pos}"
            if op == _OP_CHUNK:
                _note_lost_chunk(scan, f.read(size - pos - 9))
            break
        body = f.read(length)
        try:
            if op == _OP_CHUNK:
                last = _chunk(scan, pos, body)
                scan.chunks.append(last)
            elif op == _OP_INDEX:
                _message_index(last, pos, body)
            elif op == _OP_SCHEMA:
                _schema(scan, body)
            elif op == _OP_CHANNEL:
                _channel(scan, body)
            elif op == _OP_MESSAGE:
                raise ValueError("a message outside a chunk (unchunked MCAP files are not salvaged)")
        except Exception as exc:
            scan.reason = f"a damaged record at byte {pos} ({_one_line(exc)})"
            if op == _OP_CHUNK:
                _note_lost_chunk(scan, body)
            break
        pos += 9 + length
        scan.end = pos
    for c in scan.chunks:  # index offsets only where every channel's index is there and agrees
        if set(c.index_offsets) != {cid for cid, n in c.counts.items() if n}:
            c.index_offsets, c.index_length = {}, 0
    return scan


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:200]


def _chunk(scan: McapScan, pos: int, body: bytes) -> ChunkScan:
    """An intact Chunk record: its records parsed (schemas and channels kept, messages counted)."""
    start, end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
    (n,) = struct.unpack_from("<I", body, 28)
    compression = body[32 : 32 + n].decode()
    at = 32 + n
    (csize,) = struct.unpack_from("<Q", body, at)
    at += 8
    if at + csize != len(body):
        raise ValueError("chunk sizes do not add up")
    data = _mcap.decompress(body[at:], compression, usize, crc)
    chunk = ChunkScan(pos, 9 + len(body), start, end, compression, csize, usize)
    k = 0
    while k < usize:
        if k + 9 > usize:
            raise ValueError("a record cut short inside a chunk")
        op, length = _RECORD.unpack_from(data, k)
        if length > usize - k - 9:
            raise ValueError("a record cut short inside a chunk")
        rec = data[k + 9 : k + 9 + length]
        if op == _OP_MESSAGE:
            if length < 22:
                raise ValueError(f"a message record of {length} bytes")
            cid, _, log, _ = _MESSAGE_HEAD.unpack_from(rec, 0)
            if cid not in scan.channels:
                raise ValueError(f"a message of unknown channel {cid}")
            if not start <= log <= end:
                raise ValueError("a message outside its chunk's time range")
            chunk.counts[cid] = chunk.counts.get(cid, 0) + 1
            chunk.index.setdefault(cid, []).append((log, k))
        elif op == _OP_SCHEMA:
            _schema(scan, rec)
        elif op == _OP_CHANNEL:
            _channel(scan, rec)
        elif op not in _KNOWN_OPS:
            raise ValueError(f"an invalid record (opcode 0x{op:02x}) inside a chunk")
        k += 9 + length
    return chunk


def _note_lost_chunk(scan: McapScan, body: bytes) -> None:
    """What the header and complete records of a damaged chunk tell of the messages lost."""
    if len(body) < 28:
        return
    start, end, _, _ = _CHUNK_HEAD.unpack_from(body, 0)
    if start <= end < 2**63:
        scan.lost_end_ns = end
    if len(body) < 32:
        return
    (n,) = struct.unpack_from("<I", body, 28)
    if n:
        return  # compressed: its records cannot be counted
    k = 40
    while k + 9 <= len(body):
        op, length = _RECORD.unpack_from(body, k)
        if op not in _KNOWN_OPS or k + 9 + length > len(body):
            break
        if op == _OP_MESSAGE:
            scan.lost_messages += 1
        k += 9 + length


def _message_index(chunk: ChunkScan | None, pos: int, body: bytes) -> None:
    """A MessageIndex record after ``chunk``: kept if it agrees with the chunk's messages."""
    if chunk is None or len(body) < 6:
        return
    cid, n = struct.unpack_from("<HI", body, 0)
    if 6 + n != len(body) or n != 16 * chunk.counts.get(cid, -1):
        return
    chunk.index_offsets[cid] = pos
    chunk.index_length = pos + 9 + len(body) - (chunk.offset + chunk.length)


def _schema(scan: McapScan, body: bytes) -> None:
    rec = BytesIO(body)
    (sid,) = struct.unpack("<H", _mcap.read_exact(rec, 2))
    scan.schemas[sid] = _mcap.Schema(
        sid, _mcap.read_string(rec), _mcap.read_string(rec), _mcap.read_string(rec)
    )


def _channel(scan: McapScan, body: bytes) -> None:
    rec = BytesIO(body)
    cid, sid = struct.unpack("<HH", _mcap.read_exact(rec, 4))
    schema = scan.schemas.get(sid)
    if schema is None:
        raise ValueError(f"channel {cid} names schema {sid}, which is not in the file")
    topic, encoding = _mcap.read_string(rec), _mcap.read_string(rec)
    scan.channels[cid] = _mcap.Channel(cid, schema.name, topic, encoding, _mcap.read_bytes(rec))
