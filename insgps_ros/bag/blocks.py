"""A bag's messages a block at a time (:class:`RecordBlock`): MCAP chunks read and indexed with numpy.

What :meth:`insgps_ros.bag.BagReader.record_blocks` yields: from a one-file
MCAP bag whose chunks do not overlap in time, a block per chunk, its messages
located from the chunk's MessageIndex records (or by one scan of the chunk);
from any other bag, blocks of consecutive messages of rosbags' reader.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from itertools import pairwise
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.rosbag2 import Reader
from rosbags.rosbag2 import storage_mcap as _mcap

from insgps_ros.bag.common import BagError

__all__ = ["RecordBlock", "chunk_blocks", "grouped_blocks", "single_mcap"]


class RecordBlock:
    """Consecutive messages of a bag (in log-time order) as one byte buffer: what the offline host reads.

    Attributes
    ----------
    topics : list of str
        Topic names; ``topic[k]`` is an index into it.
    topic : ndarray of int, shape (N,)
        Topic of each message.
    ns : ndarray of int64, shape (N,)
        Log times, ns.
    start, size : ndarray of int64, shape (N,)
        Offset and length of each message's CDR bytes in ``buffer``.
    buffer : ndarray of uint8
        The bytes (e.g. a decompressed MCAP chunk).
    """

    __slots__ = ("buffer", "ns", "size", "start", "topic", "topics")

    def __init__(
        self, topics: list[str], topic: NDArray, ns: NDArray, start: NDArray, size: NDArray, buffer: NDArray
    ) -> None:
        self.topics, self.topic, self.ns, self.start, self.size, self.buffer = (
            topics,
            topic,
            ns,
            start,
            size,
            buffer,
        )

    def __len__(self) -> int:
        return len(self.ns)

    def record(self, i: int) -> bytes:
        """The CDR bytes of message ``i``."""
        a = int(self.start[i])
        return self.buffer[a : a + int(self.size[i])].tobytes()

    def rows(self, index: NDArray) -> NDArray | None:
        """Messages ``index`` of one length as the rows of a uint8 array (N, L); None if lengths differ."""
        if len(index) == 0:
            return np.zeros((0, 0), np.uint8)
        sizes = self.size[index]
        size = int(sizes[0])
        if np.any(sizes != size):
            return None
        mv = memoryview(self.buffer)
        joined = b"".join([mv[a : a + size] for a in self.start[index].tolist()])
        return np.frombuffer(joined, np.uint8).reshape(len(index), size)


#: MCAP Message record header after the opcode: length, channel id, sequence, log time.
_MCAP_RECORD = struct.Struct("<BQHIQ")
#: MCAP MessageIndex record header: opcode, length, channel id, length of the entries.
_MCAP_INDEX = struct.Struct("<BQHI")


def single_mcap(reader: Reader) -> Any:
    """rosbags' MCAP storage of a one-file bag whose chunks follow each other in time, else None.

    Its chunks can then be read one after the other, each in stamp order
    (:func:`chunk_blocks`), which is the order ``Reader.messages`` yields.
    """
    storage = getattr(reader, "storage", None)
    storages = getattr(storage, "storages", None)
    if storages is not None:
        if len(storages) != 1 or getattr(storage, "metadata", None) is None:
            return None
        if storage.metadata.compression_mode:
            return None  # (message or file compression)
        storage = storages[0]
    if not isinstance(storage, _mcap.McapReader) or not storage.chunks or storage.bio is None:
        return None
    chunks = sorted(storage.chunks, key=lambda c: c.chunk_start_offset)
    for a, b in pairwise(chunks):
        if a.message_end_time > b.message_start_time:
            return None  # overlapping chunks: rosbags merges them
    if not all(c.compression in _mcap.DECOMPRESSORS for c in chunks):
        return None
    return storage


def chunk_blocks(storage: Any, wanted: set[str]) -> Iterator[RecordBlock]:
    """The messages of ``wanted`` topics, a :class:`RecordBlock` per MCAP chunk, in log-time order.

    Parameters
    ----------
    storage : rosbags.rosbag2.storage_mcap.McapReader
        As :func:`single_mcap` returns it.
    wanted : set of str
        Topic names; the blocks' ``topics`` are these, sorted.

    Raises
    ------
    BagError
        A chunk that ends inside a record.
    """
    topics = sorted(wanted)
    index = {name: k for k, name in enumerate(topics)}
    channel_topic = {cid: index.get(ch.topic, -1) for cid, ch in storage.channels.items()}
    unpack = _MCAP_RECORD.unpack_from
    bio = storage.bio
    for chunk in sorted(storage.chunks, key=lambda c: c.chunk_start_offset):
        bio.seek(chunk.chunk_start_offset + 9 + 24)
        crc = int.from_bytes(_mcap.read_exact(bio, 4), "little")
        bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
        data = _mcap.decompress(
            _mcap.read_exact(bio, chunk.compressed_size), chunk.compression, chunk.uncompressed_size, crc
        )
        buffer = np.frombuffer(data, np.uint8)
        indexed = _indexed_messages(storage, chunk, data, buffer, channel_topic)
        if indexed is not None:
            if len(indexed[0]):
                yield RecordBlock(topics, *indexed, buffer)
            continue
        end = len(data)
        pos = 0
        tp, ns, st, sz = [], [], [], []
        while pos < end:
            if data[pos] == 0x05:
                _, length, cid, _, log = unpack(data, pos)
                k = channel_topic.get(cid, -1)
                if k >= 0:
                    tp.append(k)
                    ns.append(log)
                    st.append(pos + 31)
                    sz.append(length - 22)
            else:
                length = int.from_bytes(data[pos + 1 : pos + 9], "little")
            pos += 9 + length
        if pos != end:
            raise BagError(f"truncated record in the MCAP chunk at offset {chunk.chunk_start_offset}")
        if not ns:
            continue
        ns_a = np.array(ns, np.int64)
        order = None if np.all(ns_a[1:] >= ns_a[:-1]) else np.argsort(ns_a, kind="stable")
        arrays = [np.array(tp, np.int32), ns_a, np.array(st, np.int64), np.array(sz, np.int64)]
        if order is not None:
            arrays = [a[order] for a in arrays]
        yield RecordBlock(topics, *arrays, buffer)


def _indexed_messages(
    storage: Any, chunk: Any, data: bytes, buffer: NDArray, channel_topic: dict[int, int]
) -> tuple[NDArray, NDArray, NDArray, NDArray] | None:
    """A chunk's messages from its MessageIndex records (numpy, no loop over the records), or None.

    Only when the index accounts for every Message record of the chunk: the
    indexed records are checked in place (opcode, channel, log time) and the
    bytes between them walked (schemas and channels only). Sorted by log time
    and then offset, the order of a scan sorted stably by log time.

    Returns
    -------
    (topic, ns, start, size) or None
        As :class:`RecordBlock` takes them (wanted topics only).
    """
    if not chunk.message_index_offsets:
        return None
    bio = storage.bio
    cids, logs, offs = [], [], []
    for cid, offset in chunk.message_index_offsets.items():
        bio.seek(offset)
        op, _, c, n = _MCAP_INDEX.unpack(_mcap.read_exact(bio, _MCAP_INDEX.size))
        if op != 0x07 or c != cid or n % 16:
            return None
        e = np.frombuffer(_mcap.read_exact(bio, n), "<u8").reshape(-1, 2)
        cids.append(np.full(len(e), cid, np.int64))
        logs.append(e[:, 0])
        offs.append(e[:, 1])
    cid_a = np.concatenate(cids)
    off = np.concatenate(offs).astype(np.int64)
    log = np.concatenate(logs).astype(np.int64)
    size = len(data)
    if len(off) == 0 or off.min() < 0 or off.max() + 31 > size:
        return None
    by_off = np.argsort(off, kind="stable")
    off, log, cid_a = off[by_off], log[by_off], cid_a[by_off]

    def field(at: NDArray, n: int, dtype: str) -> NDArray:
        return buffer[at[:, None] + np.arange(n)].copy().view(dtype)[:, 0]

    length = field(off + 1, 8, "<u8").astype(np.int64)
    if (
        np.any(buffer[off] != 0x05)
        or np.any(field(off + 9, 2, "<u2") != cid_a)
        or np.any(field(off + 15, 8, "<u8").astype(np.int64) != log)
        or np.any(length < 22)
    ):
        return None
    ends = off + 9 + length
    if np.any(ends[:-1] > off[1:]) or ends[-1] > size:
        return None
    # The bytes not covered by indexed messages must hold no Message record.
    gaps = [(0, int(off[0]))]
    between = np.flatnonzero(ends[:-1] != off[1:])
    gaps += [(int(ends[i]), int(off[i + 1])) for i in between.tolist()]
    gaps.append((int(ends[-1]), size))
    for a, b in gaps:
        while a < b:
            if data[a] == 0x05 or a + 9 > b:
                return None
            a += 9 + int.from_bytes(data[a + 1 : a + 9], "little")
        if a != b:
            return None
    lookup = np.full(int(cid_a.max()) + 1, -1, np.int32)
    for cid, k in channel_topic.items():
        if cid < len(lookup):
            lookup[cid] = k
    topic = lookup[cid_a]
    keep = topic >= 0
    order = np.lexsort((off[keep], log[keep]))
    return topic[keep][order], log[keep][order], (off[keep] + 31)[order], (length[keep] - 22)[order]


def grouped_blocks(messages: Iterator[tuple[str, int, bytes]], size: int = 1000) -> Iterator[RecordBlock]:
    """:class:`RecordBlock` of ``size`` messages at a time from ``(topic, stamp_ns, data)``.

    Parameters
    ----------
    messages : iterator of (str, int, bytes)
        Topic, log time (ns) and CDR bytes of each message, as ``BagReader.raw_messages`` yields.
    size : int, optional
        Messages per block (the last one may hold fewer). Default 1000.
    """
    index: dict[str, int] = {}
    topics: list[str] = []
    tp, ns, parts = [], [], []
    for topic, stamp_ns, data in messages:
        k = index.get(topic)
        if k is None:
            k = index[topic] = len(topics)
            topics.append(topic)
        tp.append(k)
        ns.append(stamp_ns)
        parts.append(bytes(data))
        if len(parts) >= size:
            yield _joined(topics, tp, ns, parts)
            tp, ns, parts = [], [], []
    if parts:
        yield _joined(topics, tp, ns, parts)


def _joined(topics: list[str], tp: list[int], ns: list[int], parts: list[bytes]) -> RecordBlock:
    sizes = np.array([len(p) for p in parts], np.int64)
    starts = np.zeros(len(parts), np.int64)
    np.cumsum(sizes[:-1], out=starts[1:])
    buffer = np.frombuffer(b"".join(parts), np.uint8)
    return RecordBlock(list(topics), np.array(tp, np.int32), np.array(ns, np.int64), starts, sizes, buffer)
