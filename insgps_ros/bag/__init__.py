"""Streaming rosbag2 reader and writer (MCAP storage, CDR, ROS 2 Jazzy types).

A thin layer over the ``rosbags`` library for the offline bag runner. Messages
are streamed one at a time (the writer buffers at most one ~1 MiB MCAP chunk);
nothing here builds whole-bag arrays. Time stamps in this layer are int
nanoseconds (``stamp_ns``, the rosbag2 log time); the plain data of
:mod:`insgps_ros.graph.types` use float seconds.

Speed (issue 5): :meth:`BagReader.messages` yields :class:`BagMessage` objects
that keep the CDR bytes and deserialise only when an attribute is first read;
:meth:`BagWriter.write` copies such an untouched message as its bytes, and
serialises IMU, NavSatFix and Odometry messages with the encoders of
:mod:`insgps_ros.graph.cdr`; :meth:`BagWriter.write_cdr` takes bytes made by
``imu_to_cdr``/``fix_to_cdr``/``odom_to_cdr``. Records are appended to rosbags'
MCAP chunk directly (same file as rosbags writes, checked by the tests).

Written bags are rosbag2 directories, metadata version 9, storage ``mcap``,
with the offered QoS profile of every topic recorded, so that they open in
Foxglove and play with ``ros2 bag play`` (Jazzy).

Errors a user can cause (missing path, not a bag, corrupt file, missing topic,
existing output) raise :class:`BagError` with a one-line message. A bag whose
writer was killed, or a copy cut short, is read up to its first damaged byte
(:attr:`BagReader.damage` says what was lost); ``insgps reindex`` gives it its
summary back (:mod:`.reindex`). :class:`BagWriter` writes so that a kill
loses at most its open chunk (1 s of log time).

Modules, one job each: :mod:`.reader` (:class:`BagReader`), :mod:`.message`
(the lazy :class:`BagMessage`, :func:`decoded`), :mod:`.blocks`
(:class:`RecordBlock`: MCAP chunks read and indexed with numpy),
:mod:`.writer` (:class:`BagWriter`, the ``QOS_*`` profiles),
:mod:`.mcap_append` (the writer's direct MCAP record append), :mod:`.metadata`
(``metadata.yaml``), :mod:`.scan` (an MCAP file's data section read without its
summary), :mod:`.reindex` (``insgps reindex``) and :mod:`.common`
(:class:`BagError`, :func:`typestore`, :func:`msg_types`).
"""

from insgps_ros.bag.blocks import RecordBlock
from insgps_ros.bag.common import BagError, msg_types, typestore
from insgps_ros.bag.message import BagMessage, decoded
from insgps_ros.bag.reader import BagReader
from insgps_ros.bag.writer import QOS_LATCHED, QOS_RELIABLE, QOS_SENSOR, QOS_TF, BagWriter

__all__ = [
    "QOS_LATCHED",
    "QOS_RELIABLE",
    "QOS_SENSOR",
    "QOS_TF",
    "BagError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "RecordBlock",
    "decoded",
    "msg_types",
    "typestore",
]
