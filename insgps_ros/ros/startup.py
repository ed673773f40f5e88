"""Start-up of the console scripts, before and around ``rclpy.init`` (this module needs no rclpy).

What a ROS user meets in the first second of a node:

* Ctrl-C while the modules are still being imported ends the process quietly
  with status 0 (:func:`quiet_interrupt`), as it does later;
* the command line: a node takes ROS arguments only (after ``--ros-args``);
  anything else, such as ``--remap FROM:=TO`` or the deprecated bare
  ``FROM:=TO`` that rcl would apply silently, is one line and status 2
  (:func:`node_arguments`), and ``-h`` lists the node's parameters;
* a ``--params-file`` that does not exist is one line, not rclpy's RCLError
  traceback (:func:`missing_params_files`);
* ``-p NAME:=VALUE`` that a node-named section of a parameter file overrides
  (rcl applies ``/**`` entries, ``-p`` among them, before the node's own
  section, so the file wins whatever the order) is a warning naming both
  (:func:`shadowed_overrides`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: Exit status of a node whose command line or parameters are unusable.
EXIT_USAGE = 2


@contextlib.contextmanager
def quiet_interrupt() -> Iterator[None]:
    """Ctrl-C inside the block (the imports of a console script): exit with status 0, no traceback."""
    try:
        yield
    except KeyboardInterrupt:
        raise SystemExit(0) from None


@dataclass
class HeldStderr:
    """What :func:`stderr_held` holds back; ``discard()`` drops it."""

    keep: bool = True

    def discard(self) -> None:
        """Do not write the held output out."""
        self.keep = False


@contextlib.contextmanager
def stderr_held() -> Iterator[HeldStderr]:
    """Hold back what C code writes to file descriptor 2 in the block; write it out after, unless discarded.

    rcl logs lines of its own when it cannot parse the ROS arguments; the user
    gets one line naming the problem instead.
    """
    held = HeldStderr()
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable descriptor 2
        yield held
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield held
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            if held.keep:
                tmp.seek(0)
                data = tmp.read()
                if data:
                    sys.stderr.buffer.write(data)
                    sys.stderr.flush()


@dataclass
class RosArgs:
    """The parts of a ``--ros-args`` section this package looks at.

    Attributes
    ----------
    params_files : list of str
        ``--params-file FILE``, in order.
    overrides : list of str
        Names given by ``-p NAME:=VALUE`` / ``--param NAME:=VALUE`` (without a node prefix).
    namespace : str
        From ``-r __ns:=NS``, else ``/``.
    """

    params_files: list[str] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)
    namespace: str = "/"


def parse_ros_args(ros: Sequence[str]) -> RosArgs:
    """The parameter files and ``-p`` names of ROS arguments (without the ``--ros-args`` delimiters)."""
    out = RosArgs()
    it = iter(ros)
    for a in it:
        if a == "--params-file":
            value = next(it, None)
            if value is not None:
                out.params_files.append(value)
        elif a in ("-r", "--remap"):
            value = next(it, None) or ""
            if value.startswith("__ns:="):
                out.namespace = value.split(":=", 1)[1] or "/"
        elif a in ("-p", "--param"):
            value = next(it, None)
            if value is not None and ":=" in value:
                name = value.split(":=", 1)[0]
                if ":" not in name:  # NODE:NAME:=VALUE applies to one node only
                    out.overrides.append(name)
    return out


def node_arguments(prog: str, plain: Sequence[str]) -> tuple[int | None, str | None]:
    """What to do with a node's non-ROS arguments.

    Returns
    -------
    status, line : (int or None, str or None)
        ``(None, None)``: nothing to do; ``(0, None)``: ``-h``/``--help`` (the
        caller prints the usage); ``(2, line)``: an error to log.
    """
    if not plain:
        return None, None
    if any(a in ("-h", "--help") for a in plain):
        return 0, None
    hint = "--ros-args -r FROM:=TO -p NAME:=VALUE --params-file FILE"
    if any(a in ("--remap", "-r") or a.startswith("--remap=") for a in plain):
        hint = "--ros-args -r FROM:=TO (bringup takes --remap FROM:=TO)"
    return EXIT_USAGE, (
        f"unexpected argument(s) {' '.join(plain)!r}: {prog} takes ROS arguments only, after --ros-args "
        f"(e.g. {hint})"
    )


def missing_params_files(files: Sequence[str]) -> str | None:
    """One line for the first parameter file that cannot be read, or None."""
    for f in files:
        path = Path(f)
        if not path.is_file():
            return f"parameter file {f} not found (--params-file)"
        if not os.access(path, os.R_OK):
            return f"parameter file {f} is not readable (--params-file)"
    return None


def _node_section(section: object, node_name: str, namespace: str) -> bool:
    """True if a parameter-file section is the node's own (not ``/**``): rcl applies it after ``/**``."""
    key = str(section)
    if "*" in key:
        wild = key.rstrip("/").split("/")[-1]
        return wild == node_name and key not in ("/**", "**")
    fq = f"{namespace.rstrip('/')}/{node_name}"
    return key in (node_name, fq, fq.lstrip("/"))


def shadowed_overrides(node_name: str, ros: RosArgs) -> list[str]:
    """Warnings for ``-p`` names that a node-named section of a ``--params-file`` sets too.

    rcl stores ``-p`` as a ``/**`` entry, and rclpy (as rclcpp) applies a
    node's own section after ``/**``: ``--params-file f.yaml -p x:=1`` keeps
    the file's ``fusion_node: x`` whatever the order on the command line.
    """
    from insgps_ros.graph.params import ParameterError, flatten, read_yaml

    out = []
    for f in ros.params_files:
        try:
            doc = read_yaml(Path(f).read_text())
        except (OSError, ParameterError, Exception):  # rcl reports unreadable files itself
            continue
        if not isinstance(doc, dict):
            continue
        for section, body in doc.items():
            if not _node_section(section, node_name, ros.namespace) or not isinstance(body, dict):
                continue
            keys = flatten(body.get("ros__parameters") or {})
            for name in ros.overrides:
                if name in keys:
                    out.append(
                        f"-p {name} is overridden by section {section!r} of {f} (rcl applies a node's "
                        f"own section after /** and -p): {name} = {keys[name]!r}; put {name} under /** "
                        "in the file, or drop it there"
                    )
    return out


def usage(prog: str, node_name: str) -> str:
    """``-h``: how to run the node, and its parameters (from the schema)."""
    from insgps_ros.graph.params import declared

    lines = [
        f"usage: {prog} [--ros-args [-p NAME:=VALUE] [--params-file FILE] [-r FROM:=TO] [-r __ns:=NS]]",
        "",
        f"parameters of {node_name} (insgps_ros.graph.params):",
    ]
    for p in declared(node_name):
        lines.append(f"  {p.name} ({p.type_name}, default {p.default!r}): {p.description}")
    return "\n".join(lines)
