"""What the bag reader and writer share: the error they raise and the ROS 2 Jazzy typestore."""

from __future__ import annotations

from functools import cache

from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from insgps_ros.graph.msgs import MsgTypes

__all__ = ["BagError", "msg_types", "one_line", "typestore"]


class BagError(Exception):
    """Unusable bag input or output; ``str(err)`` is one line for the user."""


def one_line(text: object, limit: int = 300) -> str:
    """``text`` as one line for an error message: whitespace runs made one space, cut to ``limit`` characters.

    Parameters
    ----------
    text : object
        Anything ``str`` takes (an exception, say).
    limit : int, optional
        Most characters returned; a longer text ends in ``...``. Default 300.

    Returns
    -------
    str
    """
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


@cache
def typestore() -> Typestore:
    """The shared ROS 2 Jazzy rosbags typestore (cached)."""
    return get_typestore(Stores.ROS2_JAZZY)


@cache
def msg_types() -> MsgTypes:
    """Message factory over :func:`typestore`, for :mod:`insgps_ros.graph.msgs`."""
    return MsgTypes.from_typestore(typestore())
