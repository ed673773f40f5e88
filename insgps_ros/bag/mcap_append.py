"""Append Message records to rosbags' open MCAP chunk directly, and close chunks with numpy.

The fast path of :class:`~insgps_ros.bag.writer.BagWriter`: the same file as
rosbags' ``Writer.write`` writes (checked by the tests), without its
per-message objects and checks. It relies on the attributes of rosbags
0.10-0.11's writer and MCAP storage, which :func:`direct_mcap` checks; with
any other layout the writer goes through ``Writer.write``.
"""

from __future__ import annotations

import struct
from collections import defaultdict
from functools import cache, partial
from io import BytesIO
from itertools import chain
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.rosbag2 import CompressionMode, Writer
from rosbags.rosbag2 import storage_mcap as _mcap
from rosbags.rosbag2.storage_mcap import McapWriter

__all__ = [
    "CHUNK_SPAN_NS",
    "MCAP_CHUNK_SIZE",
    "ChunkBuffer",
    "append_mcap",
    "direct_mcap",
    "mcap_block_dtype",
]

#: MCAP Message record: opcode, record length, channel id, sequence, log time, publish time.
_MCAP_MESSAGE = struct.Struct("<BQHIQQ")
#: rosbags closes an MCAP chunk once it holds more than this many bytes (McapWriter.write).
MCAP_CHUNK_SIZE = 1 << 20
#: ... and once it spans this much log time, ns: a killed writer loses at most the open chunk.
CHUNK_SPAN_NS = 1_000_000_000


def direct_mcap(writer: Writer) -> McapWriter | None:
    """The writer's MCAP storage if records can be appended to it directly, else None.

    :func:`append_mcap` does what ``Writer.write`` + ``McapWriter.write`` of
    rosbags 0.10-0.11 do, without their per-message objects and checks (about
    three times faster). It relies on their attributes, which are checked here;
    with any other storage or rosbags layout, messages go through ``Writer.write``.
    """
    storage = getattr(writer, "storage", None)
    if type(storage) is not McapWriter or writer.compression_mode == CompressionMode.MESSAGE:
        return None
    chunk = getattr(storage, "chunk", None)
    needed = (
        all(hasattr(writer, a) for a in ("counts", "min_timestamp", "max_timestamp"))
        and all(hasattr(storage, a) for a in ("channel_stats", "message_start_time", "message_end_time"))
        and callable(getattr(storage, "close_chunk", None))
        and all(hasattr(chunk, a) for a in ("bio", "msgs", "message_start_time", "message_end_time"))
    )
    if not needed:
        return None
    fast_close = all(hasattr(_mcap, f) for f in ("write_string", "write_record", "PendingChunk")) and all(
        hasattr(storage, a) for a in ("compressor", "compression", "bio", "chunks")
    )
    if fast_close and _mcap_version()[:2] in ((0, 10), (0, 11)):
        storage.close_chunk = partial(_close_chunk, storage)  # type: ignore[method-assign]
        bio = ChunkBuffer()
        if chunk.bio.tell():
            bio.write(chunk.bio.getvalue())
        chunk.bio = bio
    return storage


def _mcap_version() -> tuple[int, ...]:
    """rosbags' version as integers (the layout :func:`_close_chunk` follows is 0.10-0.11's)."""
    from importlib.metadata import version

    try:
        return tuple(int(p) for p in version("rosbags").split(".")[:2])
    except Exception:
        return ()


class ChunkBuffer:
    """The open chunk's records as a list of byte strings: ``BytesIO``'s ``write``/``tell``/``getvalue``.

    A chunk of the offline host's output is written once, when it closes, with
    no growing buffer to copy into and out of (:func:`_close_chunk` writes the
    pieces of an uncompressed chunk to the file as they are).
    """

    __slots__ = ("parts", "size")

    def __init__(self) -> None:
        self.parts: list[bytes | memoryview] = []
        self.size = 0

    def write(self, data: bytes | memoryview) -> int:
        if type(data) is not bytes:
            data = bytes(data)
        self.parts.append(data)
        self.size += len(data)
        return len(data)

    def write_array(self, a: NDArray) -> None:
        """Append a C-contiguous array's bytes without copying them (the array must not change)."""
        view = memoryview(a).cast("B")
        self.parts.append(view)  # type: ignore[arg-type]
        self.size += len(view)

    def tell(self) -> int:
        return self.size

    def getvalue(self) -> bytes:
        return b"".join(self.parts)

    def getbuffer(self) -> memoryview:
        return memoryview(self.getvalue())


def _message_index(msgs: list) -> bytes:
    """A channel's MessageIndex entries (``(log_time, offset)`` tuples, or (N, 2) arrays of them) as bytes."""
    if all(type(item) is tuple for item in msgs):  # (records written one by one: no array to make)
        return struct.pack(f"<{2 * len(msgs)}Q", *chain.from_iterable(msgs))
    pieces: list[NDArray] = []
    run: list[tuple[int, int]] = []
    for item in msgs:
        if isinstance(item, np.ndarray):
            if run:
                pieces.append(np.array(run, "<u8").reshape(-1, 2))
                run = []
            pieces.append(item)
        else:
            run.append(item)
    if run:
        pieces.append(np.array(run, "<u8").reshape(-1, 2))
    return (pieces[0] if len(pieces) == 1 else np.concatenate(pieces)).astype("<u8").tobytes()


#: Chunks smaller than this go to the file in one write (with their indexes); larger ones as their pieces.
_JOIN_BELOW = 1 << 16


def _close_chunk(storage: McapWriter) -> None:
    """``McapWriter.close_chunk`` of rosbags 0.10-0.11 with the message indexes packed at once.

    The same bytes (``test_direct_mcap_append_writes_what_rosbags_writes``); rosbags
    writes every index entry with two calls, a third of the output's writing time.
    An uncompressed chunk's records go to the file as the pieces they were written in;
    a small chunk, with its indexes, in one write (a bag closes a chunk every second of
    log time: most of the replay's are a few kB of its 1 Hz topics).
    """
    chunk = storage.chunk
    bio = chunk.bio
    size = bio.tell()
    if storage.compression or not isinstance(bio, ChunkBuffer):
        data = [storage.compressor(bio.getvalue())]
    else:
        data = bio.parts
    compressed = sum(len(d) for d in data)
    compression = storage.compression.encode()
    head = struct.pack("<QQQI", chunk.message_start_time, chunk.message_end_time, size, 0)
    head += struct.pack("<I", len(compression)) + compression + struct.pack("<Q", compressed)
    out = storage.bio
    chunk_start = out.tell()
    first = struct.pack("<BQ", 0x06, len(head) + compressed) + head
    chunk_end = chunk_start + len(first) + compressed
    offsets: list[tuple[int, int]] = []
    indexes: list[bytes] = []
    at = chunk_end
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, at))
        index = _message_index(msgs)
        indexes.append(struct.pack("<BQHI", 0x07, 6 + len(index), cid, len(index)) + index)
        at += len(indexes[-1])
    if compressed < _JOIN_BELOW:
        out.write(b"".join([first, *data, *indexes]))
    else:
        out.write(first)
        for d in data:
            out.write(d)
        out.write(b"".join(indexes))
    rec = BytesIO()
    rec.write(
        struct.pack(
            "<QQQQI",
            chunk.message_start_time,
            chunk.message_end_time,
            chunk_start,
            chunk_end - chunk_start,
            len(offsets) * 10,
        )
    )
    for cid, offset in offsets:
        rec.write(struct.pack("<HQ", cid, offset))
    rec.write(struct.pack("<Q", at - chunk_end))
    _mcap.write_string(rec, storage.compression)
    rec.write(struct.pack("<QQ", compressed, size))
    storage.chunks.append(rec)
    storage.chunk = _mcap.PendingChunk(2**63 - 1, 0, ChunkBuffer(), defaultdict(list))  # type: ignore[arg-type]


def append_mcap(
    writer: Writer,
    storage: McapWriter,
    cid: int,
    ns: int,
    data: bytes | memoryview,
    span: int = CHUNK_SPAN_NS,
) -> None:
    """Append one Message record to the open chunk (see :func:`direct_mcap`).

    Parameters
    ----------
    writer : rosbags.rosbag2.Writer
        The open rosbag2 writer (its message counts and time range are kept).
    storage : McapWriter
        Its MCAP storage, as :func:`direct_mcap` returns it.
    cid : int
        Channel (connection) id.
    ns : int
        Log time, ns (also the publish time of the record).
    data : bytes or memoryview
        The message's CDR bytes, with their encapsulation header.
    span : int, optional
        The chunk is closed once it spans this much log time, ns (or holds 1 MiB). Default
        :data:`CHUNK_SPAN_NS`.
    """
    chunk = storage.chunk
    bio = chunk.bio
    chunk.msgs[cid].append((ns, bio.tell()))
    bio.write(_MCAP_MESSAGE.pack(0x05, 22 + len(data), cid, 0, ns, ns))
    bio.write(data)
    if ns < chunk.message_start_time:
        chunk.message_start_time = ns
    if ns > chunk.message_end_time:
        chunk.message_end_time = ns
    if ns < storage.message_start_time:
        storage.message_start_time = ns
    if ns > storage.message_end_time:
        storage.message_end_time = ns
    storage.channel_stats[cid] += 1
    writer.counts[cid] += 1
    if ns < writer.min_timestamp:
        writer.min_timestamp = ns
    if ns > writer.max_timestamp:
        writer.max_timestamp = ns
    if bio.tell() > MCAP_CHUNK_SIZE or chunk.message_end_time - chunk.message_start_time >= span:
        storage.close_chunk()


@cache
def mcap_block_dtype(size: int) -> Any:
    """numpy record of an MCAP Message record (header as :data:`_MCAP_MESSAGE`) with ``size`` data bytes."""
    fields = [("op", "u1"), ("len", "<u8"), ("cid", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")]
    return np.dtype([*fields, ("data", f"V{size}")])
