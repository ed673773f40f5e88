"""Harness for process-level live tests: real node processes and a listener over real DDS.

Every test gets a ROS domain of its own (:func:`free_domain_id`, or the
``domain_id`` fixture of ``conftest.py``), so test sessions of other people on
the same machine, and processes a previous test left behind, never meet it.
Processes are started from this venv's console scripts (:func:`script`) with
:func:`ros_env`; a :class:`Listener` subscribes (and publishes) from the test
process on its own rclpy context, spun in a background thread.

Rules that keep these tests reliable on a loaded 2-core machine:

* wait for discovery before publishing (``Listener.wait_for_subscribers``,
  ``Listener.wait_for_publishers``, or ``insgps play --wait-for-subscribers``),
  never sleep a fixed time and hope;
* generous timeouts (they only bound a failure), never an assertion on wall-clock speed.

Example
-------
::

    def test_fusion_diagnostics(domain_id):
        with Listener(domain_id) as ls, NodeProcess("fusion_node", domain_id=domain_id) as node:
            ls.listen("/diagnostics", DiagnosticArray, OUTPUT_QOS)
            assert ls.wait_for("/diagnostics", 2, timeout=30), node.stderr
            assert node.interrupt() == 0
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import itertools
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import pytest

__all__ = [
    "Listener",
    "NodeProcess",
    "free_domain_id",
    "release_domain_id",
    "ros_env",
    "script",
]

#: Domain ids handed out: 1..200 (Fast DDS supports up to 232; 0 is everyone's default).
DOMAIN_RANGE = range(1, 201)
#: Fixed domain of ``test_ros_live.py`` (``INSGPS_TEST_DOMAIN_ID``, default 73): never handed out.
RESERVED_DOMAINS = frozenset({int(os.environ.get("INSGPS_TEST_DOMAIN_ID", "73"))})
#: Lock files that make a domain id private to one process of this machine (any user, any checkout).
LOCK_DIR = Path(tempfile.gettempdir()) / "insgps_ros_domains"
#: Seconds a process gets to end after SIGINT / to exit, unless the test says otherwise.
DEFAULT_TIMEOUT = 60.0

_counter = itertools.count()
_held: dict[int, int] = {}  # domain id -> file descriptor holding its lock


def _lock_dir() -> Path:
    if not LOCK_DIR.is_dir():
        with contextlib.suppress(FileExistsError):
            LOCK_DIR.mkdir(mode=0o1777)
        with contextlib.suppress(OSError):
            LOCK_DIR.chmod(0o1777)  # shared by every user of the machine (sticky, like /tmp)
    return LOCK_DIR


def free_domain_id() -> int:
    """A ROS_DOMAIN_ID no other process on this machine holds; held until released or exit.

    The search starts at a place derived from the pid and a counter, and a
    domain is taken only if its lock file (``LOCK_DIR/<id>.lock``, ``flock``)
    can be locked: parallel test sessions (other checkouts, other users) that
    use this harness never share a domain. The lock goes with the process.

    Returns
    -------
    int
        A domain id in :data:`DOMAIN_RANGE`, not in :data:`RESERVED_DOMAINS`.

    Raises
    ------
    RuntimeError
        Every domain is taken.
    """
    lock_dir = _lock_dir()
    n = len(DOMAIN_RANGE)
    start = (os.getpid() * 37 + next(_counter) * 7) % n
    for k in range(n):
        domain = DOMAIN_RANGE[(start + k) % n]
        if domain in _held or domain in RESERVED_DOMAINS:
            continue
        path = lock_dir / f"{domain}.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            continue  # another user's lock file we may not open: theirs
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                continue
            raise
        with contextlib.suppress(OSError):
            os.fchmod(fd, 0o666)
        _held[domain] = fd
        return domain
    raise RuntimeError(f"no free ROS domain id in {DOMAIN_RANGE.start}..{DOMAIN_RANGE.stop - 1}")


def release_domain_id(domain_id: int) -> None:
    """Give back a domain id from :func:`free_domain_id` (no-op if not held)."""
    fd = _held.pop(domain_id, None)
    if fd is not None:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def ros_env(domain_id: int, **extra: object) -> dict[str, str]:
    """The environment for a node process on ``domain_id``.

    ``os.environ`` plus ``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
    (discovery stays on this machine), ``PYTHONUNBUFFERED=1`` (output reaches
    the files as it is written) and ``RCUTILS_COLORIZED_OUTPUT=0``; the
    deprecated ``ROS_LOCALHOST_ONLY`` is dropped (Jazzy warns when both are
    set). ``extra`` is added last (values as ``str``).
    """
    env = dict(os.environ)
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.update(
        ROS_DOMAIN_ID=str(int(domain_id)),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        PYTHONUNBUFFERED="1",
        RCUTILS_COLORIZED_OUTPUT="0",
    )
    env.update({k: str(v) for k, v in extra.items()})
    return env


def script(name: str) -> str:
    """Path of console script ``name`` of this venv (``insgps``, ``fusion_node``, ``bringup`` ...)."""
    path = Path(sys.executable).parent / name
    if not path.exists():
        raise FileNotFoundError(f"no console script {name!r} next to {sys.executable} (make venv)")
    return str(path)


# ------------------------------------------------------------------------------------------------
# processes
# ------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _sigint_not_ignored() -> Iterator[None]:
    """While starting a child: SIGINT not ignored, so that the child can be interrupted.

    A process started in the background by a non-interactive shell (``make test &``,
    some CI runners) has SIGINT ignored, children inherit that over ``exec``, and
    Python then installs no KeyboardInterrupt handler: :meth:`NodeProcess.interrupt`
    would do nothing.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) != signal.SIG_IGN
    ):
        yield
        return
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


class NodeProcess:
    """A console script of this venv as a process on a test's domain (a context manager).

    Parameters
    ----------
    name : str
        Console script name (see :func:`script`), or a path to an executable.
    *args : str
        Its arguments.
    domain_id : int
        ROS_DOMAIN_ID of the process (:func:`ros_env`).
    env : mapping, optional
        Extra environment variables.
    cwd : path, optional
        Working directory.
    command : sequence of str, optional
        The whole command line instead of ``[script(name), *args]`` (``name``
        is then only a label), e.g. ``["sh", "-c", ". install/setup.sh; exec ..."]``.

    Attributes
    ----------
    proc : subprocess.Popen or None
        The process once started.

    Notes
    -----
    stdout and stderr go to temporary files, readable at any time through
    :attr:`stdout` and :attr:`stderr`. The process runs in a session of its
    own: leaving the ``with`` block kills whatever of it is still running.
    """

    def __init__(
        self,
        name: str,
        *args: str,
        domain_id: int,
        env: Mapping[str, object] | None = None,
        cwd: str | Path | None = None,
        command: Sequence[str] | None = None,
    ) -> None:
        self.name = name
        if command is not None:
            self.argv = [str(a) for a in command]
        else:
            exe = name if os.sep in name else script(name)
            self.argv = [exe, *(str(a) for a in args)]
        self.env = ros_env(domain_id, **dict(env or {}))
        self.cwd = cwd
        self.proc: subprocess.Popen[bytes] | None = None
        self._dir: tempfile.TemporaryDirectory[str] | None = None
        self._final: dict[str, str] = {}

    # -- lifecycle

    def start(self) -> NodeProcess:
        """Start the process (``__enter__`` does)."""
        if self.proc is not None:
            raise RuntimeError(f"{self.name} already started")
        self._dir = tempfile.TemporaryDirectory(prefix=f"insgps_{Path(self.name).name}_")
        out = open(Path(self._dir.name) / "stdout", "wb")  # closed below: Popen has its own copies
        err = open(Path(self._dir.name) / "stderr", "wb")
        try:
            with _sigint_not_ignored():
                self.proc = subprocess.Popen(
                    self.argv,
                    stdin=subprocess.DEVNULL,
                    stdout=out,
                    stderr=err,
                    env=self.env,
                    cwd=self.cwd,
                    start_new_session=True,
                )
        finally:
            out.close()
            err.close()
        return self

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.kill()
        for stream in ("stdout", "stderr"):
            self._final[stream] = self._read(stream)
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    def kill(self) -> None:
        """SIGKILL the process and anything it started (its session), and reap it."""
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)  # children left after the leader exited
        proc.wait()

    # -- state and output

    @property
    def alive(self) -> bool:
        """Whether the process is still running."""
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        """Exit status (negative: killed by that signal), None while running."""
        return None if self.proc is None else self.proc.poll()

    def _read(self, stream: str) -> str:
        if stream in self._final:
            return self._final[stream]
        if self._dir is None:
            return ""
        try:
            return (Path(self._dir.name) / stream).read_bytes().decode("utf-8", errors="replace")
        except FileNotFoundError:
            return ""

    @property
    def stdout(self) -> str:
        """Everything the process wrote to stdout so far."""
        return self._read("stdout")

    @property
    def stderr(self) -> str:
        """Everything the process wrote to stderr so far (the ROS log goes here)."""
        return self._read("stderr")

    def output(self) -> str:
        """stdout and stderr, labelled, for assertion messages."""
        return f"--- {self.name} stdout:\n{self.stdout}\n--- {self.name} stderr:\n{self.stderr}"

    # -- waiting and signals

    def _require(self) -> subprocess.Popen[bytes]:
        if self.proc is None:
            raise RuntimeError(f"{self.name} not started")
        return self.proc

    def wait(self, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Wait for the process to exit; its exit status. Kill it and fail the test on timeout."""
        proc = self._require()
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"{self.name} did not exit within {timeout} s\n{self.output()}")

    def interrupt(self, timeout: float = DEFAULT_TIMEOUT) -> int:
        """SIGINT (Ctrl-C), then :meth:`wait`; the exit status. Kill and fail on timeout."""
        proc = self._require()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGINT)
        return self.wait(timeout)

    def wait_for_text(self, text: str, timeout: float = DEFAULT_TIMEOUT, stream: str = "stderr") -> bool:
        """Wait until ``text`` appears in ``stream`` (``stdout`` or ``stderr``); False on timeout or exit."""
        deadline = time.monotonic() + timeout
        while True:
            if text in self._read(stream):
                return True
            if not self.alive:
                return text in self._read(stream)
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)


# ------------------------------------------------------------------------------------------------
# listener
# ------------------------------------------------------------------------------------------------
class Listener:
    """Subscriptions and publishers of the test process on their own rclpy context (a context manager).

    One node on a private ``rclpy.Context`` of ``domain_id``, spun by a
    ``SingleThreadedExecutor`` in a background thread. Every rclpy call on the
    node (creating subscriptions and publishers) runs in that thread, so tests
    may call :meth:`listen` and :meth:`publisher` at any time.

    Parameters
    ----------
    domain_id : int
        ROS domain (the processes': see :func:`ros_env`).
    name : str
        Node name.

    Notes
    -----
    The test process gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` in its
    environment (the node processes have it; both sides of discovery must agree).
    """

    def __init__(self, domain_id: int, name: str = "insgps_test_listener") -> None:
        self.domain_id = int(domain_id)
        self.name = name
        self._cond = threading.Condition()
        self._messages: dict[str, list[tuple[int, Any]]] = {}
        self._subscriptions: dict[str, Any] = {}
        self._calls: queue.Queue[tuple[Callable[[], Any], queue.Queue[tuple[bool, Any]]]] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.context: Any = None
        self.node: Any = None
        self.executor: Any = None

    # -- lifecycle

    def __enter__(self) -> Listener:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=self.domain_id)
        try:
            self.node = rclpy.create_node(self.name, context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            rclpy.try_shutdown(context=self.context)
            raise
        self._thread = threading.Thread(target=self._spin, name=f"{self.name}-spin", daemon=True)
        self._thread.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Stop the spinning thread and shut the context down. Idempotent."""
        import rclpy

        if self._thread is not None:
            self._stop.set()
            self.executor.wake()
            self._thread.join(timeout=30.0)
            if self._thread.is_alive():  # pragma: no cover - a bug: the test must not hang
                raise RuntimeError(f"{self.name}: spin thread did not stop")
            self._thread = None
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=10.0)
            self.executor = None
        if self.node is not None:
            self.node.destroy_node()
            self.node = None
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)
            self.context = None

    def _spin(self) -> None:
        while not self._stop.is_set():
            while True:
                try:
                    fn, reply = self._calls.get_nowait()
                except queue.Empty:
                    break
                try:
                    reply.put((True, fn()))
                except BaseException as exc:  # handed to the caller
                    reply.put((False, exc))
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                if self._stop.is_set() or not self.context.ok():
                    return
                raise

    def _call(self, fn: Callable[[], Any], timeout: float = 30.0) -> Any:
        """Run ``fn`` in the spinning thread; its result (or its exception, raised here)."""
        if self._thread is None:
            raise RuntimeError(f"{self.name}: not started (use it as a context manager)")
        reply: queue.Queue[tuple[bool, Any]] = queue.Queue()
        self._calls.put((fn, reply))
        self.executor.wake()
        ok, value = reply.get(timeout=timeout)
        if not ok:
            raise value
        return value

    # -- subscriptions

    def listen(self, topic: str, msg_type: Any, qos: Any, raw: bool = False) -> Any:
        """Subscribe to ``topic``; every message is recorded as ``(time.monotonic_ns(), msg)``.

        Parameters
        ----------
        topic : str
            Absolute topic name (the key of :meth:`messages`).
        msg_type : type
            rclpy message class.
        qos : rclpy.qos.QoSProfile or int
            Subscription QoS. A best-effort subscription matches best-effort
            and reliable publishers; give it a depth that holds a burst.
        raw : bool
            Record the serialized CDR ``bytes`` instead of message objects.

        Returns
        -------
        rclpy.subscription.Subscription
        """
        with self._cond:
            if topic in self._subscriptions:
                raise ValueError(f"{topic}: already listened to")
            self._messages[topic] = []
        store = self._messages[topic]
        cond = self._cond

        def callback(msg: Any) -> None:
            stamp = time.monotonic_ns()
            with cond:
                store.append((stamp, msg))
                cond.notify_all()

        sub = self._call(lambda: self.node.create_subscription(msg_type, topic, callback, qos, raw=raw))
        self._subscriptions[topic] = sub
        return sub

    def messages(self, topic: str) -> list[tuple[int, Any]]:
        """``(receive_monotonic_ns, msg_or_bytes)`` of ``topic`` so far, in arrival order (a copy)."""
        with self._cond:
            return list(self._messages[topic])

    def count(self, topic: str) -> int:
        """Messages received on ``topic`` so far."""
        with self._cond:
            return len(self._messages[topic])

    def clear(self, topic: str) -> None:
        """Forget the messages received on ``topic`` so far."""
        with self._cond:
            self._messages[topic].clear()

    def wait_for(self, topic: str, n: int, timeout: float = DEFAULT_TIMEOUT) -> bool:
        """Wait until at least ``n`` messages of ``topic`` arrived; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while len(self._messages[topic]) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.5))
        return True

    def wait_quiet(self, topic: str, quiet: float, timeout: float = DEFAULT_TIMEOUT) -> int:
        """Wait until nothing arrived on ``topic`` for ``quiet`` seconds (at most ``timeout``); the count."""
        start = time.monotonic()
        with self._cond:
            while True:
                store = self._messages[topic]
                last = max(store[-1][0] / 1e9, start) if store else start
                now = time.monotonic()
                if now - last >= quiet or now - start >= timeout:
                    return len(store)
                self._cond.wait(0.05)

    def wait_for_publishers(self, topic: str, n: int = 1, timeout: float = DEFAULT_TIMEOUT) -> bool:
        """Wait until the subscription to ``topic`` is matched with ``n`` publishers; False on timeout."""
        sub = self._subscriptions[topic]
        return _poll(lambda: sub.get_publisher_count() >= n, timeout)

    # -- publishers and the graph

    def publisher(self, topic: str, msg_type: Any, qos: Any) -> Any:
        """A publisher on the listener's node (``publish`` may be called from the test thread)."""
        return self._call(lambda: self.node.create_publisher(msg_type, topic, qos))

    @staticmethod
    def wait_for_subscribers(publisher: Any, n: int = 1, timeout: float = DEFAULT_TIMEOUT) -> bool:
        """Wait until ``publisher`` is matched with ``n`` subscriptions; False on timeout."""
        return _poll(lambda: publisher.get_subscription_count() >= n, timeout)

    def publishers_info(self, topic: str) -> list[Any]:
        """``get_publishers_info_by_topic``: the publishers of ``topic`` this node has discovered."""
        return list(self.node.get_publishers_info_by_topic(topic))

    def subscriptions_info(self, topic: str) -> list[Any]:
        """``get_subscriptions_info_by_topic``: the subscriptions of ``topic`` this node has discovered."""
        return list(self.node.get_subscriptions_info_by_topic(topic))

    def wait_for_graph(
        self,
        topic: str,
        n: int = 1,
        timeout: float = DEFAULT_TIMEOUT,
        node: str | None = None,
        kind: str = "pub",
    ) -> list[Any]:
        """Wait until ``n`` publishers (``kind="sub"``: subscriptions) of ``topic`` are discovered.

        The DDS endpoint is discovered before the ROS node it belongs to (rmw
        reports ``_NODE_NAME_UNKNOWN_`` until then), so give ``node`` to check names.

        Returns
        -------
        list of rclpy.topic_endpoint_info.TopicEndpointInfo
            The matching endpoints of node ``node`` (any node if None; fewer than ``n`` on timeout).
        """
        infos = self.publishers_info if kind == "pub" else self.subscriptions_info

        def found() -> list[Any]:
            return [i for i in infos(topic) if node is None or i.node_name == node]

        _poll(lambda: len(found()) >= n, timeout)
        return found()


def _poll(predicate: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(period)
    return True
