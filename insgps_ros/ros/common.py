"""Shared pieces of the rclpy hosts: parameters from the schema, QoS, clock, logging, ``main``.

Every node of the package is a :class:`ComponentNode`: it declares exactly
the parameters :func:`insgps_ros.graph.params.declared` lists for its name,
each with its type and a ``ParameterDescriptor`` (description, constraints,
read-only: the components read their parameters once, at start), and reads
them into the plain validated dict the components take. A bad parameter
(unknown key, wrong type, invalid value) is logged as one line naming the key
and the process exits with status 2.

Topic names: outputs and the closed-loop topics are relative (``ins/odom``,
``odometry/filtered`` ...), so they resolve to the contract's ``/ins/odom``
... in the root namespace and follow a node's namespace (the free INS:
``/ins_free/odom``); ``/diagnostics`` is absolute, as diagnostic aggregators expect; sensor topics
come from the ``imu_topic`` / ``gnss_topic`` parameters (absolute by default).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from functools import lru_cache
from pathlib import Path
from typing import Any

import rclpy
import rclpy.logging
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription

from insgps_ros.graph.msgs import MsgTypes
from insgps_ros.graph.params import ParameterError, Value, check_value
from insgps_ros.graph.plausibility import LOG_PERIOD
from insgps_ros.graph.types import DIAG_ERROR, DIAG_WARN, ns_to_t
from insgps_ros.ros import schema
from insgps_ros.ros.args import split_ros_args
from insgps_ros.ros.executor import LeanExecutor
from insgps_ros.ros.startup import (
    missing_params_files,
    node_arguments,
    parse_ros_args,
    shadowed_overrides,
    stderr_held,
    usage,
)
from insgps_ros.sim.scenario import SimulatedRun, load_scenario, simulate

#: Sensor inputs (and the simulated sensors' outputs): best effort, so best-effort and reliable
#: publishers and ``ros2 bag play`` all reach the subscriptions; volatile; and a queue for a second
#: of a 1 kHz IMU (rclpy's sensor-data profile keeps 5), so a subscriber that falls behind for a
#: moment (a burst from a player catching up, a slow callback) catches up instead of losing samples.
SENSOR_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
#: The nodes' sensor subscriptions: SENSOR_QOS with a queue of 10,000, so that a burst from a
#: stranger on the topic (10,000 copies of a message at once) evicts no genuine sample before the
#: node takes them (a wake-up takes every queued message: LeanExecutor).
SENSOR_IN_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10000,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
#: Outputs: reliable, depth 10, volatile; reliable and best-effort subscribers both receive them.
OUTPUT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: ``/ins/reset`` and ``/ins/imu_bias`` (both directions): reliable (DESIGN.md section 3).
CORRECTION_QOS = OUTPUT_QOS
#: ``/ins/odom`` into the fusion: reliable, with room for a second of a 1 kHz INS should the
#: fusion fall behind (the lost-correction test compares consecutive states).
INS_ODOM_IN_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: ``/datum``: latched (reliable, transient local, keep last 1), so a late subscriber gets it.
DATUM_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: ``/tf`` as tf2_ros's TransformBroadcaster publishes it (``DynamicBroadcasterQoS``): reliable,
#: volatile, keep last 100.
TF_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

#: ``/clock`` as rclpy's and rclcpp's time sources subscribe it: best effort, keep last 1.
CLOCK_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.BEST_EFFORT,
    durability=DurabilityPolicy.VOLATILE,
)
#: Where ``imu_sim_node`` announces the stamp of scenario time zero to ``gps_sim_node``.
START_TIME_TOPIC = "sim/start_time"
#: Latched, so a simulator that starts later still gets it.
START_TIME_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)

#: No default QoS-event handlers (the "incompatible QoS" / "incompatible type" warnings) on the
#: graph's own publishers and its internal subscriptions: rclpy's executor visits every handler on
#: every wait, and at the IMU rate that costs more than the navigation. The sensor-input
#: subscriptions keep theirs: a driver offering an incompatible QoS is reported.
QUIET_PUB = PublisherEventCallbacks(use_default_callbacks=False)
QUIET_SUB = SubscriptionEventCallbacks(use_default_callbacks=False)

#: Exit status of a node whose parameters are unusable.
EXIT_BAD_PARAMETERS = 2


@lru_cache(maxsize=1)
def msg_types() -> MsgTypes:
    """The rclpy message classes, for the conversions of :mod:`insgps_ros.graph.msgs`."""
    return MsgTypes.from_rclpy()


def parameter_overrides(node: Node) -> dict[str, Parameter]:
    """The parameter overrides the node was created with (files, ``-p``, ``parameter_overrides``).

    rclpy keeps them in ``Node._parameter_overrides`` (Humble to Jazzy) and has
    no public accessor; without them an unknown key in a parameter file would be
    ignored silently, against the contract (DESIGN.md section 4).
    """
    overrides = getattr(node, "_parameter_overrides", None)
    return dict(overrides) if isinstance(overrides, dict) else {}


def declare_parameters(node: Node, node_name: str) -> dict[str, Value]:
    """Declare the schema parameters of ``node_name`` on ``node`` and read them.

    Returns
    -------
    dict
        Every schema parameter (defaults, overridden by this node's), validated.

    Raises
    ------
    ParameterError
        One line naming the key.
    """
    overrides = parameter_overrides(node)
    schema.check_known(overrides)
    schema.check_others(node_name, {k: v.value for k, v in overrides.items()})
    raw: dict[str, Any] = {}
    for spec in schema.specs(node_name):
        ptype = Parameter.Type[spec.ros_type]
        descriptor = ParameterDescriptor(
            name=spec.name,
            type=ptype.value,
            description=spec.description,
            additional_constraints=spec.constraints,
            read_only=spec.read_only,
        )
        override = overrides.get(spec.name)
        try:
            if override is not None and override.type_ == Parameter.Type.NOT_SET:
                # rcl reads an empty YAML list (``datum: []``) as an override without a type.
                if not spec.by_type:
                    raise ParameterError(f"parameter {spec.name!r} has no value (an empty list?)")
                param = node.declare_parameter(spec.name, ptype, descriptor, ignore_override=True)
            elif override is not None and override.type_ != ptype:
                # An integer for a float is accepted offline, so here too (promoted); a value
                # of another kind is rejected with the offline reader's message.
                value = schema.promote(spec, override.value)
                check_value(spec.name, schema.plain(value))
                if spec.by_type and isinstance(value, list) and not value:
                    # rclpy reads an empty list as BYTE_ARRAY; keep the declared type.
                    param = node.declare_parameter(spec.name, ptype, descriptor, ignore_override=True)
                else:
                    param = node.declare_parameter(spec.name, value, descriptor, ignore_override=True)
            elif spec.by_type:
                param = node.declare_parameter(spec.name, ptype, descriptor)
            else:
                param = node.declare_parameter(spec.name, spec.default, descriptor)
        except ParameterError:
            raise
        except (InvalidParameterTypeException, InvalidParameterValueException, TypeError, ValueError) as exc:
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ParameterError(f"parameter {spec.name!r}: {reason}") from None
        if spec.by_type and param.value is None:
            # Declared by type (rclpy cannot declare an empty DOUBLE_ARRAY), then given its empty
            # default: an uninitialised parameter makes every GetParameters request that names it
            # fail (``ros2 param get``, ``ros2 param dump``).
            empty = Parameter(spec.name, ptype, [])
            result = node.set_parameters([empty])[0]
            if not result.successful:  # pragma: no cover - rclpy refused its own type
                raise ParameterError(f"parameter {spec.name!r}: {result.reason}")
            param = node.get_parameter(spec.name)
        raw[spec.name] = param.value
    return schema.read(node_name, raw)


class ComponentNode(Node):
    """A node hosting one component: its schema parameters are declared and read on construction.

    Parameters
    ----------
    node_name : str
        One of the schema's node names (``params.FUSION`` ...); also the node's name.
    **kwargs
        ``rclpy.node.Node`` keyword arguments (``namespace``, ``cli_args``,
        ``parameter_overrides``, ``context`` ...).

    Attributes
    ----------
    values : dict
        Validated parameters (every schema key).

    Raises
    ------
    ParameterError
        After logging it (one line naming the key).
    """

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._startup_lines: list[str] = []
        #: Messages that could not be decoded, per topic (:meth:`undecodable`).
        self.undecodable_counts: dict[str, int] = {}
        self._logged: dict[str, float] = {}  # cause -> time.monotonic() of its last line
        try:
            self.values = declare_parameters(self, node_name)
        except ParameterError as exc:
            self.get_logger().error(str(exc))
            self.destroy_node()
            raise

    def startup_info(self, line: str) -> None:
        """An INFO line about the node's start, logged by :meth:`announce`.

        The hosts announce once every node they create has been created, so an
        unusable parameter of a later node is the only line a failed start prints.
        """
        self._startup_lines.append(line)

    def announce(self) -> None:
        """Log the start-up lines (:meth:`startup_info`)."""
        for line in self._startup_lines:
            self.get_logger().info(line)
        self._startup_lines.clear()

    def output(self, msg_type: Any, topic: str, qos: QoSProfile) -> Publisher:
        """A publisher of the graph, without default QoS-event handlers (:data:`QUIET_PUB`)."""
        return self.create_publisher(msg_type, topic, qos, event_callbacks=QUIET_PUB)

    def internal_input(
        self, msg_type: Any, topic: str, callback: Callable[[Any], None], qos: QoSProfile, raw: bool = True
    ) -> Subscription:
        """A subscription to the graph's own topic (raw CDR by default), without QoS-event handlers."""
        return self.create_subscription(msg_type, topic, callback, qos, raw=raw, event_callbacks=QUIET_SUB)

    def decoded_input(
        self,
        msg_type: Any,
        topic: str,
        callback: Callable[[Any], None],
        qos: QoSProfile,
        decode: Callable[[bytes], Any] | None = None,
        quiet: bool = False,
    ) -> Subscription:
        """A subscription whose messages are decoded here, so that none can end the node.

        The message arrives as CDR bytes and goes through ``decode`` (default:
        rclpy's deserialiser of ``msg_type``); what it gives goes to ``callback``.
        A message it cannot decode is counted and logged (:meth:`undecodable`),
        not dropped silently (rmw's own deserialiser does that) nor raised.
        ``quiet``: without QoS-event handlers (the graph's own topics, :data:`QUIET_SUB`).
        """
        decoder = decode or (lambda data: deserialize_message(data, msg_type))
        name = self.resolve_topic_name(topic)

        def on_message(data: bytes) -> None:
            try:
                value = decoder(data)
            except Exception as exc:  # whatever a deserialiser raises on hostile bytes
                self.undecodable(name, reason_of(exc))
                return
            callback(value)

        events = QUIET_SUB if quiet else None
        return self.create_subscription(msg_type, topic, on_message, qos, raw=True, event_callbacks=events)

    def undecodable(self, topic: str, reason: str, count: int = 1) -> None:
        """``count`` messages of ``topic`` could not be decoded (the last: ``reason``): counted, one WARN per
        topic per 10 s."""
        n = self.undecodable_counts[topic] = self.undecodable_counts.get(topic, 0) + count
        line = f"{topic}: message undecodable, {reason} ({n} in all)"
        self.log_limited(f"undecodable {topic}", DIAG_WARN, line)

    def log_limited(self, cause: str, level: int, line: str) -> None:
        """:meth:`log` ``line`` unless a line of ``cause`` went out in the last 10 s (LOG_PERIOD)."""
        now = time.monotonic()
        if now - self._logged.get(cause, -LOG_PERIOD) < LOG_PERIOD:
            return
        self._logged[cause] = now
        self.log(level, line)

    def fail(self, line: str) -> ParameterError:
        """Log ``line`` (unusable parameters), destroy the node; the exception for the caller to raise."""
        self.get_logger().error(line)
        self.destroy_node()
        return ParameterError(line)

    @property
    def spin_period(self) -> float:
        """s, the ``spin_period`` its executor wakes at most once per (0 where the node has none)."""
        value = self.values.get("spin_period", 0.0)
        return float(value) if isinstance(value, (int, float)) else 0.0

    def float_param(self, name: str) -> float:
        """A validated float parameter."""
        return schema.as_float(self.values, name)

    def int_param(self, name: str) -> int:
        """A validated int parameter."""
        return schema.as_int(self.values, name)

    def str_param(self, name: str) -> str:
        """A validated string parameter."""
        return schema.as_str(self.values, name)

    def bool_param(self, name: str) -> bool:
        """A validated bool parameter."""
        return schema.as_bool(self.values, name)

    def now_s(self) -> float:
        """The node clock (ROS time: wall or ``/clock`` with ``use_sim_time``), float seconds."""
        return ns_to_t(self.get_clock().now().nanoseconds)

    def log(self, level: int, line: str) -> None:
        """Log a component's line: ``DIAG_OK`` -> info, ``DIAG_WARN`` -> warning, ``DIAG_ERROR`` -> error."""
        logger = self.get_logger()
        if level >= DIAG_ERROR:
            logger.error(line)
        elif level == DIAG_WARN:
            logger.warning(line)
        else:
            logger.info(line)


def reason_of(exc: BaseException) -> str:
    """An exception as a short phrase for a log line (its first line, without rmw's source location)."""
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text.split(", at /")[0][:160]


class SimShared:
    """The simulated run that the simulator nodes of one process share.

    ``simulate`` is deterministic for a scenario and seed, so two simulator
    nodes agree anyway; sharing saves the work. (They share their time origin
    through ``/sim/start_time``, in one process or several.)
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._runs: dict[tuple[str, int], SimulatedRun] = {}

    def run(self, scenario: str, seed: int) -> SimulatedRun:
        """The simulated run of ``scenario`` (name or path) and ``seed``.

        Raises
        ------
        ParameterError
            No such scenario, or an invalid one (one line naming the parameter).
        """
        with self._lock:
            key = (scenario, seed)
            if key not in self._runs:
                try:
                    sc = load_scenario(scenario)
                except FileNotFoundError as exc:
                    raise ParameterError(f"parameter 'scenario': {exc}") from None
                except (ValueError, TypeError, KeyError, OSError) as exc:
                    line = f"parameter 'scenario': invalid scenario {scenario!r}: {exc}"
                    raise ParameterError(line) from None
                self._runs[key] = simulate(sc, seed)
            return self._runs[key]


def init_ros(prog: str, logger_name: str, argv0: str, ros_args: list[str]) -> int | None:
    """``rclpy.init`` with the ROS arguments; a one-line error and the exit status if they are unusable.

    A missing ``--params-file`` and arguments rcl rejects are one line (rcl's own
    log lines about them are held back), not rclpy's RCLError traceback; ``-p``
    names that a node's own file section overrides are warned about.
    """
    logger = rclpy.logging.get_logger(logger_name)
    info = parse_ros_args(ros_args)
    line = missing_params_files(info.params_files)
    if line is not None:
        logger.error(line)
        return EXIT_BAD_PARAMETERS
    with stderr_held() as held:
        try:
            rclpy.init(args=[argv0, "--ros-args", *ros_args] if ros_args else [argv0])
        except Exception as exc:  # RCLError, UnknownROSArgsError: rcl has logged its own line
            held.discard()
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            logger.error(f"ROS arguments {' '.join(ros_args)!r}: {first}")
            return EXIT_BAD_PARAMETERS
    for warning in shadowed_overrides(logger_name, info):
        logger.warning(warning)
    return None


#: Environment variable: a file the node writes a cProfile of its spinning to, at exit (make bench).
PROFILE_ENV = "INSGPS_PROFILE"


def _spin(executor: LeanExecutor) -> None:
    """``executor.spin()``, under cProfile when :data:`PROFILE_ENV` names an output file."""
    path = os.environ.get(PROFILE_ENV)
    if not path:
        executor.spin()
        return
    import cProfile
    import time

    profile = cProfile.Profile(time.thread_time)  # CPU of the spinning thread: not the wait, not DDS threads
    try:
        profile.runcall(executor.spin)
    finally:
        profile.dump_stats(path)


def spin_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """``main`` of a node module: arguments, init, create, spin, clean shutdown; the exit status.

    Parameters
    ----------
    factory : callable
        The node class (its ``NODE`` attribute is the schema node name).
    args : list of str, optional
        The command line with the program name (default ``sys.argv``).

    Ctrl-C (``KeyboardInterrupt``, or ``ExternalShutdownException`` once rclpy's
    signal handler has shut the context down) ends it with status 0, also while
    the node is being created; unusable arguments or parameters end it with
    :data:`EXIT_BAD_PARAMETERS` and one line.
    """
    argv = list(sys.argv if args is None else args) or ["node"]
    prog = Path(argv[0]).name
    node_name = str(getattr(factory, "NODE", prog))
    plain, ros_args = split_ros_args(argv[1:])
    code, line = node_arguments(prog, plain)
    if code == 0:
        print(usage(prog, node_name))
        return 0
    if line is not None:
        rclpy.logging.get_logger(node_name).error(line)
        return EXIT_BAD_PARAMETERS
    failed = init_ros(prog, node_name, argv[0], ros_args)
    if failed is not None:
        return failed
    node: Node | None = None
    status = 0
    try:
        node = factory()
        if isinstance(node, ComponentNode):
            node.announce()
        executor = LeanExecutor(period=node.spin_period if isinstance(node, ComponentNode) else 0.0)
        executor.add_node(node)
        _spin(executor)
    except ParameterError:
        status = EXIT_BAD_PARAMETERS
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # Ctrl-C while the node was being created: rclpy reports the shut-down context as an error.
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status
