"""A lean single-threaded executor for the graph's nodes: one wait, then everything that is ready.

rclpy's ``SingleThreadedExecutor`` gathers the nodes' entities into a new wait
set with a context manager per entity, and hands out one callback per
``spin_once``, taking one message per subscription per wait. Measured with
Jazzy's rclpy 7.1 on the 2-core machine of the README, a node with one raw
subscription and an empty callback costs 0.6 ms of CPU per message that way:
at 100 Hz the executor, not the navigation, is most of ``fusion_node``'s load.

:class:`LeanExecutor` waits once per cycle, then serves every ready timer,
every message queued on every ready subscription, in the order they were
published (their DDS source timestamps: so a player's IMU samples and fixes
reach the components in the bag's order, whichever topic's queue DDS filled
first), services, clients and QoS-event waitables. Callbacks run in the
spinning thread, one at a time, as with the single-threaded executor (every
callback group is served that way); coroutine callbacks and tasks are not
supported (the package's nodes use neither). A node with an ``end_of_batch()``
method has it called after the subscription callbacks of each wake-up: the
nodes keep the IMU samples of one wake-up and process them as a block.

No message ends a node: a callback that raises (a bug the nodes' own screening
missed) is logged as one ERROR line naming the exception and where it came
from, at most once per callback per 10 s, and the executor goes on.

With a ``period`` (the nodes' ``spin_period`` parameter) it wakes at most once
per period: before waiting it sleeps until a period has passed since the last
wake-up, and the wait then returns at once with everything DDS queued meanwhile. On the 2-core VM
of the README a wake-up of a Python thread costs 100-250 us of CPU however
little it does, so at 100 Hz and more the wake-ups, not the messages, are most
of a node's load; the price is up to one period of latency (the queues are deep
enough for it: the nodes' ``SENSOR_IN_QOS`` keeps 10,000 samples, so a burst from
a stranger on the topic evicts no genuine sample from it either).

    executor = LeanExecutor(context=context, period=0.02)
    executor.add_node(node)
    executor.spin()
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Coroutine
from typing import Any

from rclpy.context import Context
from rclpy.exceptions import InvalidHandle
from rclpy.executors import (
    Executor,
    ExternalShutdownException,
    ShutdownException,
    TimeoutException,
    TimeoutObject,
)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.logging import get_logger
from rclpy.subscription import Subscription
from rclpy.utilities import timeout_sec_to_nsec

#: Seconds between two log lines about one callback that raised.
ERROR_LOG_PERIOD = 10.0


def _run(coroutine: Coroutine[Any, Any, Any]) -> None:
    """Run a coroutine that does not await anything pending (rclpy's waitable ``execute``)."""
    try:
        coroutine.send(None)
    except StopIteration:
        return
    coroutine.close()
    raise RuntimeError("LeanExecutor does not run coroutines that wait")


class LeanExecutor(Executor):
    """Single-threaded executor: one wait per cycle, every ready entity served (see the module docstring).

    Parameters
    ----------
    context : rclpy.context.Context, optional
        The nodes' context (rclpy's default context if None).
    period : float, optional
        s, shortest time between two wake-ups (0: wake for every message).
    """

    def __init__(self, *, context: Context | None = None, period: float = 0.0) -> None:
        super().__init__(context=context)
        self.period = period
        self._next_wake = 0.0  # time.monotonic() before which spin_once does not wait again (s)
        self._subs: list[Any] = []
        self._timers: list[Any] = []
        self._services: list[Any] = []
        self._clients: list[Any] = []
        self._waitables: list[Any] = []
        self._guards: list[Any] = []
        self._batch_ends: list[Any] = []
        self._failed: dict[str, float] = {}  # callback -> time.monotonic() of its last ERROR line
        #: Callbacks that raised (each is logged at most once per ERROR_LOG_PERIOD).
        self.callback_errors = 0

    def _collect(self) -> None:
        """The nodes' entities (again every cycle: a node may add or destroy one in a callback)."""
        nodes = self.get_nodes()
        self._subs = [s for n in nodes for s in n.subscriptions]
        self._timers = [t for n in nodes for t in n.timers]
        self._services = [s for n in nodes for s in n.services]
        self._clients = [c for n in nodes for c in n.clients]
        self._waitables = [w for n in nodes for w in n.waitables]
        self._guards = [g for n in nodes for g in n.guards] + [self._guard, self._sigint_gc]
        self._batch_ends = [f for n in nodes if callable(f := getattr(n, "end_of_batch", None))]

    def spin_once(self, timeout_sec: float | TimeoutObject | None = None) -> None:
        """Wait up to ``timeout_sec`` (None: forever) and run every callback that is ready."""
        self._collect()
        timeout = timeout_sec.timeout if isinstance(timeout_sec, TimeoutObject) else timeout_sec
        if self.period > 0.0:  # the messages since the last wake-up queue up in DDS meanwhile
            rest = self._next_wake - time.monotonic()
            if rest > 0.0:
                time.sleep(rest)  # <= period: Ctrl-C on a DDS thread waits this long at most
        try:
            self._wait_and_run(timeout_sec_to_nsec(timeout))
        except TimeoutException:
            pass

    def spin_once_until_future_complete(
        self, future: Any, timeout_sec: float | TimeoutObject | None = None
    ) -> None:
        """As :meth:`spin_once` (futures of service clients are completed by it)."""
        self.spin_once(timeout_sec)

    def _wait_and_run(self, timeout_nsec: int) -> None:
        events = 0
        for w in self._waitables:
            events += w.get_num_entities().num_events
        context = self._context.handle
        assert context is not None
        with context:
            wait_set = _rclpy.WaitSet(
                len(self._subs),
                len(self._guards),
                len(self._timers),
                len(self._clients),
                len(self._services),
                events,
                context,
            )
        wait_set.clear_entities()
        for s in self._subs:
            wait_set.add_subscription(s.handle)
        for c in self._clients:
            wait_set.add_client(c.handle)
        for s in self._services:
            wait_set.add_service(s.handle)
        for t in self._timers:
            wait_set.add_timer(t.handle)
        for g in self._guards:
            wait_set.add_guard_condition(g.handle)
        for w in self._waitables:
            w.add_to_wait_set(wait_set)
        wait_set.wait(timeout_nsec)
        self._next_wake = time.monotonic() + self.period
        if self._is_shutdown:
            raise ShutdownException()
        if not self._context.ok():
            raise ExternalShutdownException()

        ready = wait_set.get_ready_entities("timer")
        for t in self._timers:
            if t.handle.pointer in ready:
                try:
                    if not t.handle.is_timer_ready():  # a cancelled timer (rcl)
                        continue
                    t.handle.call_timer()
                except InvalidHandle:
                    continue
                self._call(t.callback)
        ready = wait_set.get_ready_entities("subscription")
        taken: list[tuple[int, int, Any, tuple[Any, ...]]] = []
        for i, s in enumerate(self._subs):
            if s.handle.pointer in ready:
                self._take_all(s, i, taken)
        taken.sort(key=lambda item: (item[0], item[1]))  # publication order (stable per topic)
        for _, _, callback, args in taken:
            self._call(callback, *args)
        for end in self._batch_ends:  # a node may keep the messages of one wake-up and act on them here
            self._call(end)
        ready = wait_set.get_ready_entities("service")
        for srv in self._services:
            if srv.handle.pointer in ready:
                try:
                    request, header = srv.handle.service_take_request(srv.srv_type.Request)
                except InvalidHandle:
                    continue
                if header is not None:
                    self._call(self._serve, srv, request, header)
        ready = wait_set.get_ready_entities("client")
        for c in self._clients:
            if c.handle.pointer in ready:
                self._take_response(c)
        for w in self._waitables:
            if w.is_ready(wait_set):
                _run(w.execute(w.take_data()))

    def _call(self, callback: Callable[..., Any], *args: Any) -> None:
        """``callback(*args)``; an exception is logged (:data:`ERROR_LOG_PERIOD`), not raised."""
        try:
            callback(*args)
        except (ShutdownException, ExternalShutdownException):
            raise
        except Exception as exc:
            self.callback_errors += 1
            name = getattr(callback, "__qualname__", repr(callback))
            now = time.monotonic()
            if now - self._failed.get(name, -ERROR_LOG_PERIOD) < ERROR_LOG_PERIOD:
                return
            self._failed[name] = now
            where = traceback.extract_tb(exc.__traceback__)[-1]
            owner = getattr(callback, "__self__", None)
            get = getattr(owner, "get_logger", None)
            logger = get() if callable(get) else get_logger("executor")
            logger.error(
                f"{name} raised {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} "
                f"({where.filename}:{where.lineno}); the message is lost, the node goes on "
                f"({self.callback_errors} in all)"
            )

    @staticmethod
    def _serve(srv: Any, request: Any, header: Any) -> None:
        srv.send_response(srv.callback(request, srv.srv_type.Response()), header)

    @staticmethod
    def _take_all(sub: Any, order: int, taken: list[tuple[int, int, Any, tuple[Any, ...]]]) -> None:
        """Append every message queued on a ready subscription: (source stamp, order, callback, args)."""
        with_info = sub._callback_type is not Subscription.CallbackType.MessageOnly
        while True:
            try:
                item = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:
                return
            if item is None:
                return
            msg, info = item
            args = (msg, info) if with_info else (msg,)
            taken.append((info["source_timestamp"], order, sub.callback, args))

    def _take_response(self, client: Any) -> None:
        try:
            header, response = client.handle.take_response(client.srv_type.Response)
        except InvalidHandle:
            return
        if header is None:
            return
        try:
            future = client.get_pending_request(header.request_id.sequence_number)
        except KeyError:  # cancelled
            return
        future._set_executor(self)
        future.set_result(response)
