"""A rosbag2 directory's ``metadata.yaml`` (version 9), written in one piece (a new file renamed over it).

What rosbags' writer writes when it closes a bag, also for a bag still being
written (:class:`~insgps_ros.bag.BagWriter` writes it at open and as chunks
close) and for one rebuilt by ``insgps reindex``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9

#: PyYAML's C emitter where it is built (a bag being written refreshes the file once a second:
#: rosbags' pure-Python ruamel emitter took 23 ms a time, 10 % of a replay).
_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)

__all__ = ["METADATA", "TopicCount", "write_metadata"]

#: The file's name in the bag directory.
METADATA = "metadata.yaml"


@dataclass(frozen=True)
class TopicCount:
    """One topic of ``metadata.yaml``: name, type, offered QoS, type hash (RIHS01, or ``""``) and messages."""

    name: str
    msgtype: str
    qos: Sequence[Qos]
    digest: str
    count: int
    serialization_format: str = "cdr"


def write_metadata(
    bag: Path,
    files: Sequence[str],
    topics: Sequence[TopicCount],
    start_ns: int,
    end_ns: int,
    *,
    fsync: bool = False,
) -> None:
    """Write ``bag/metadata.yaml`` (rosbag2 version 9, MCAP storage) in one piece.

    Parameters
    ----------
    bag : Path
        The bag directory.
    files : sequence of str
        The storage files' names (``BAG.mcap``).
    topics : sequence of TopicCount
        Topics with their message counts.
    start_ns, end_ns : int
        Log times of the first and last message, ns (any when there is none).
    fsync : bool, optional
        Make the file durable before it replaces the old one (a power cut). Default False.
    """
    count = sum(t.count for t in topics)
    start = int(start_ns) if count else 0
    duration = max(0, int(end_ns) - start) if count else 0
    info = {
        "rosbag2_bagfile_information": {
            "version": 9,
            "storage_identifier": "mcap",
            "relative_file_paths": list(files),
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t.name,
                        "type": t.msgtype,
                        "serialization_format": t.serialization_format,
                        "offered_qos_profiles": dump_qos_v9(list(t.qos)),
                        "type_description_hash": t.digest,
                    },
                    "message_count": int(t.count),
                }
                for t in topics
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [
                {
                    "path": name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
                for name in files
            ],
            "custom_data": None,
            "ros_distro": "rosbags",
        }
    }
    text = yaml.dump(info, Dumper=_DUMPER, default_flow_style=False, sort_keys=False)
    path = bag / METADATA
    tmp = path.with_name(METADATA + ".tmp")
    with tmp.open("w", encoding="utf8") as f:
        f.write(text)
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    tmp.replace(path)
