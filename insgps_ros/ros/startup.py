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
import signal
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: Exit status of a node whose command line or parameters are unusable.
EXIT_USAGE = 2


@contextlib.contextmanager
def quiet_interrupt() -> Iterator[None]:
    """Ctrl-C inside the block (the imports of a console script): exit with status 0 once it is done.

    SIGINT is only noted while the block runs, and acted on at its end: a
    KeyboardInterrupt raised inside an extension module's initialisation comes
    out as some other error (numpy turns it into an ImportError of many lines).
    The imports take well under a second.
    """
    got: list[int] = []

    def note(signum: int, frame: object) -> None:
        got.append(signum)

    try:
        previous = signal.getsignal(signal.SIGINT)
        if previous == signal.SIG_IGN:  # started with SIGINT ignored: leave it so
            yield
            return
        signal.signal(signal.SIGINT, note)
    except ValueError:  # not the main thread: nothing to do
        yield
        return
    try:
        yield
    except KeyboardInterrupt:
        got.append(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, previous)
    if got:
        raise SystemExit(0)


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
    overrides : list of (str, str)
        ``-p NAME:=VALUE`` / ``--param NAME:=VALUE`` (without a node prefix): name and value text.
    order : list of (str, str)
        Both, in command-line order: ``("file", path)`` or ``("p", name)``.
    namespace : str
        From ``-r __ns:=NS``, else ``/``.
    """

    params_files: list[str] = field(default_factory=list)
    overrides: list[tuple[str, str]] = field(default_factory=list)
    order: list[tuple[str, str]] = field(default_factory=list)
    namespace: str = "/"


def parse_ros_args(ros: Sequence[str]) -> RosArgs:
    """The parameter files and ``-p`` overrides of ROS arguments (without the ``--ros-args`` delimiters)."""
    out = RosArgs()
    it = iter(ros)
    for a in it:
        if a == "--params-file":
            value = next(it, None)
            if value is not None:
                out.params_files.append(value)
                out.order.append(("file", value))
        elif a in ("-r", "--remap"):
            value = next(it, None) or ""
            if value.startswith("__ns:="):
                out.namespace = value.split(":=", 1)[1] or "/"
        elif a in ("-p", "--param"):
            value = next(it, None)
            if value is not None and ":=" in value:
                name, text = value.split(":=", 1)
                if ":" not in name:  # NODE:NAME:=VALUE applies to one node only
                    out.overrides.append((name, text))
                    out.order.append(("p", name))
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


def _matches(section: str, fq_name: str) -> bool:
    """True if a parameter-file section applies to the node ``fq_name`` (rcl's ``*`` and ``**``)."""
    pattern = section if section.startswith("/") else "/" + section
    if pattern == "/**":
        return True
    tokens = [t for t in pattern.split("/") if t]
    names = [t for t in fq_name.split("/") if t]

    def match(i: int, j: int) -> bool:
        if i == len(tokens):
            return j == len(names)
        if tokens[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(names) + 1))
        return j < len(names) and tokens[i] in ("*", names[j]) and match(i + 1, j + 1)

    return match(0, 0)


def shadowed_overrides(node_name: str, ros: RosArgs) -> list[str]:
    """Warnings for ``-p`` values that a ``--params-file`` entry overrides for this node.

    rcl collects parameter entries per node name in the order they first
    appear (``-p`` goes into the ``/**`` entry) and rclpy applies the entries
    that match the node in that order: with ``/**`` and ``fusion_node:``
    sections in a file, ``fusion_node:`` comes last and beats ``-p``, whatever
    the order on the command line. This replays that rule and names the winner.
    """
    from insgps_ros.graph.params import flatten, rcl_scalar, read_yaml

    fq = f"{ros.namespace.rstrip('/')}/{node_name}"
    given = dict(ros.overrides)
    entries: dict[str, dict[str, tuple[object, str]]] = {}  # section -> name -> (value, origin)
    for kind, what in ros.order:
        if kind == "p":
            entries.setdefault("/**", {})[what] = (rcl_scalar(given[what]), "-p")
            continue
        try:
            doc = read_yaml(Path(what).read_text())
        except Exception:  # rcl reports an unreadable file itself
            continue
        if not isinstance(doc, dict):
            continue
        for section, body in doc.items():
            if isinstance(body, dict):
                values = flatten(body.get("ros__parameters") or {})
                entry = entries.setdefault(str(section), {})
                entry.update({k: (v, f"section {str(section)!r} of {what}") for k, v in values.items()})
    final: dict[str, tuple[object, str]] = {}
    for section, entry in entries.items():
        if _matches(section, fq):
            final.update(entry)
    out = []
    for name, text in ros.overrides:
        value, origin = final.get(name, (None, "-p"))
        if origin != "-p" and value != rcl_scalar(text):
            out.append(
                f"-p {name}:={text} is overridden by {origin}: {name} = {value!r} (rcl applies a node's "
                f"own section after /**, where -p goes); put {name} under /** in the file, or drop it there"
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
