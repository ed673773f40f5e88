"""The message a bag reader yields: its CDR bytes, deserialised only when an attribute is first read."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rosbags.typesys.store import Typestore

from insgps_ros.bag.common import BagError, one_line

__all__ = ["BagMessage", "decoded"]


class BagMessage:
    """A message read from a bag: its CDR bytes, deserialised when first used.

    Attribute access works as on the rosbags message (``msg.header.stamp``,
    ``msg.latitude``; setting attributes too): the first one deserialises the
    bytes, once. Until then the message is only its bytes, and

    * :meth:`insgps_ros.bag.BagWriter.write` copies them unchanged into another bag,
    * ``imu_from_msg``, ``fix_from_msg`` and ``odom_from_msg`` of
      :mod:`insgps_ros.graph.msgs` decode the plain data straight from them,

    so replaying a bag deserialises nothing but what is looked at. Once
    decoded (and possibly modified), the decoded message is what is written.
    :func:`decoded` gives the rosbags message itself (for ``isinstance``,
    ``dataclasses`` and the like); pickling and copying give it too.

    Attributes
    ----------
    __msgtype__ : str
        ROS 2 type name, as on rosbags message classes.
    """

    __slots__ = ("__msgtype__", "_data", "_msg", "_path", "_typestore")

    def __init__(self, msgtype: str, data: bytes | memoryview, ts: Typestore, path: Path) -> None:
        object.__setattr__(self, "__msgtype__", msgtype)
        object.__setattr__(self, "_data", data)
        object.__setattr__(self, "_msg", None)
        object.__setattr__(self, "_typestore", ts)
        object.__setattr__(self, "_path", path)

    @property
    def __cdr__(self) -> bytes | memoryview | None:
        """The CDR bytes (with the encapsulation header) while not decoded; None once decoded."""
        return self._data if self._msg is None else None

    def _message(self) -> Any:
        msg = self._msg
        if msg is None:
            try:
                msg = self._typestore.deserialize_cdr(self._data, self.__msgtype__)
            except Exception as exc:
                raise BagError(f"{self._path}: corrupt bag data: {one_line(exc)}") from exc
            object.__setattr__(self, "_msg", msg)
        return msg

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # ROS field names start with a letter
            raise AttributeError(name)
        return getattr(self._message(), name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._message(), name, value)

    def __eq__(self, other: object) -> bool:
        if type(other) is BagMessage:
            other = other._message()
        return bool(self._message() == other)

    __hash__ = None  # type: ignore[assignment]  # like the (mutable) rosbags messages

    def __repr__(self) -> str:
        return repr(self._message())

    def __dir__(self) -> list[str]:
        return sorted(set(dir(self._message())) | {"__msgtype__", "__cdr__"})

    def __reduce__(self) -> tuple[Any, tuple[Any]]:
        return _same, (self._message(),)


def _same(x: Any) -> Any:
    return x


def decoded(msg: Any) -> Any:
    """The rosbags message object behind ``msg`` (a :class:`BagMessage`); other messages as they are."""
    return msg._message() if type(msg) is BagMessage else msg
