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

import threading
from collections.abc import Callable
from functools import lru_cache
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
from rclpy.subscription import Subscription

from insgps_ros.graph.msgs import DIAG_ERROR, DIAG_WARN, MsgTypes, ns_to_t
from insgps_ros.graph.params import ParameterError, Value, check_value
from insgps_ros.ros import schema
from insgps_ros.ros.executor import LeanExecutor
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
    raw: dict[str, Any] = {}
    for spec in schema.specs(node_name):
        ptype = Parameter.Type[spec.ros_type]
        descriptor = ParameterDescriptor(
            name=spec.name,
            type=ptype.value,
            description=spec.description,
            additional_constraints=spec.constraints,
            read_only=True,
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
        try:
            self.values = declare_parameters(self, node_name)
        except ParameterError as exc:
            self.get_logger().error(str(exc))
            self.destroy_node()
            raise

    def output(self, msg_type: Any, topic: str, qos: QoSProfile) -> Publisher:
        """A publisher of the graph, without default QoS-event handlers (:data:`QUIET_PUB`)."""
        return self.create_publisher(msg_type, topic, qos, event_callbacks=QUIET_PUB)

    def internal_input(
        self, msg_type: Any, topic: str, callback: Callable[[Any], None], qos: QoSProfile, raw: bool = True
    ) -> Subscription:
        """A subscription to the graph's own topic (raw CDR by default), without QoS-event handlers."""
        return self.create_subscription(msg_type, topic, callback, qos, raw=raw, event_callbacks=QUIET_SUB)

    def fail(self, line: str) -> ParameterError:
        """Log ``line`` (unusable parameters), destroy the node; the exception for the caller to raise."""
        self.get_logger().error(line)
        self.destroy_node()
        return ParameterError(line)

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


def spin_node(factory: Callable[[], Node], args: list[str] | None = None) -> int:
    """``main`` of a node module: init, create, spin, clean shutdown; the exit status.

    Ctrl-C (``KeyboardInterrupt``, or ``ExternalShutdownException`` once rclpy's
    signal handler has shut the context down) ends it with status 0, also while
    the node is being created; unusable parameters end it with
    :data:`EXIT_BAD_PARAMETERS` (the node has logged the line).
    """
    rclpy.init(args=args)
    node: Node | None = None
    status = 0
    try:
        node = factory()
        executor = LeanExecutor()
        executor.add_node(node)
        executor.spin()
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
