"""``bringup``: the whole graph in one process, on one rclpy executor (the launch replacement).

Nodes, in this order::

    imu_sim_node, gps_sim_node        (not with --no-sim)
    ins_node                          corrected INS: /ins/odom
    /ins_free/ins_node                free INS (ins.free: true): /ins_free/odom
    fusion_node                       /odometry/filtered, /gps/filtered, /diagnostics ...

The free INS subscribes to the global ``/imu/data`` (the ``imu_topic``
parameter is absolute) and to the fusion's global ``/ins/reset`` for its
initial state.

Every node gets the parameter file and the remaps (``--remap FROM:=TO`` is
``-r FROM:=TO`` for each node). With the simulators, the parameters that
describe the simulated sensors (initial heading, datum of the truth's
``map`` frame, lever arm, IMU grade, GNSS error correlation, levelling window
before the first manoeuvre, and with a Doppler receiver ``gnss_velocity_topic:
/gps/vel``, where ``gps_sim_node`` publishes its velocities; as ``insgps
simulate`` writes them next to a bag)
are put *under* the parameter file: the file, then ``--scenario`` / ``--seed``
/ ``--use-sim-time``, override them. ROS arguments after ``--ros-args`` apply to
every node (e.g. ``-p use_sim_time:=true``; not ``__node`` or ``__ns``)::

    ros2 run insgps_ros bringup --scenario paper_planar
    ros2 run insgps_ros bringup --no-sim --params my.yaml --use-sim-time   # + ros2 bag play --clock
    ros2 run insgps_ros bringup --remap /imu/data:=/my/imu --no-sim
"""

from __future__ import annotations

from insgps_ros.ros.startup import quiet_interrupt

with quiet_interrupt():  # Ctrl-C while importing: a quiet exit, status 0
    import argparse
    import math
    import sys
    import tempfile
    from collections.abc import Mapping, Sequence
    from dataclasses import dataclass, field
    from pathlib import Path
    from typing import Any

    import rclpy
    import rclpy.logging
    import yaml
    from rclpy.context import Context
    from rclpy.executors import (
        Executor,
        ExternalShutdownException,
        MultiThreadedExecutor,
        SingleThreadedExecutor,
    )
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from insgps_ros.graph import params
    from insgps_ros.graph.params import ParameterError, Value
    from insgps_ros.ros.args import split_ros_args
    from insgps_ros.ros.common import EXIT_BAD_PARAMETERS, ComponentNode, SimShared, init_ros
    from insgps_ros.ros.executor import LeanExecutor
    from insgps_ros.ros.fusion_node import FusionNode
    from insgps_ros.ros.gps_sim_node import GpsSimNode
    from insgps_ros.ros.imu_sim_node import ImuSimNode
    from insgps_ros.ros.ins_node import InsNode
    from insgps_ros.sim.scenario import SimulatedRun, matching_parameters

#: Namespace of the free INS.
FREE_NAMESPACE = "/ins_free"


@dataclass(frozen=True)
class Options:
    """What to start.

    Attributes
    ----------
    params_file : Path, optional
        ROS 2 parameter file for every node.
    sim : bool
        Start the simulators.
    scenario, seed : optional
        Override the simulators' ``scenario`` / ``seed`` parameters.
    remaps : tuple of str
        ``FROM:=TO`` remapping rules for every node.
    overrides : mapping
        Parameter overrides for every node (win over the file), e.g.
        ``{"initial_heading": 45.0}``; ``use_sim_time`` is accepted.
    executor : {"lean", "single", "multi"}
        See :func:`make_executor`.
    rate : float
        With the simulators: ``imu_sim_node`` publishes ``/clock`` at this many
        times real time and every node runs on it (``sim.rate``, ``use_sim_time``); 0: real time.
    """

    params_file: Path | None = None
    sim: bool = True
    scenario: str | None = None
    seed: int | None = None
    remaps: tuple[str, ...] = ()
    overrides: Mapping[str, Value] = field(default_factory=dict)
    executor: str = "lean"
    rate: float = 0.0


def sim_parameters(run: SimulatedRun) -> dict[str, Value]:
    """Parameters that describe a simulated run's sensors (as ``insgps simulate`` writes them)."""
    return matching_parameters(run)


def _node_kwargs(
    cli_files: Sequence[Path], remaps: Sequence[str], overrides: Mapping[str, Any], context: Context | None
) -> dict[str, Any]:
    cli = ["--ros-args"]
    for f in cli_files:
        cli += ["--params-file", str(f)]
    for r in remaps:
        cli += ["-r", r]
    return {
        "cli_args": cli,
        "parameter_overrides": [Parameter(k, value=v) for k, v in overrides.items()],
        "context": context,
    }


def build_nodes(options: Options, context: Context | None = None) -> list[Node]:
    """Create the graph's nodes (rclpy must be initialised); the caller spins and destroys them.

    Raises
    ------
    ParameterError
        A node's parameters are unusable (it has logged the line); the nodes
        created before it are destroyed.
    """
    files = [options.params_file] if options.params_file is not None else []
    common = dict(options.overrides)
    if options.sim and options.rate > 0.0:
        common["use_sim_time"] = True
    nodes: list[Node] = []
    try:
        with tempfile.TemporaryDirectory(prefix="insgps_bringup_") as tmp:
            if options.sim:
                shared = SimShared()
                sim_overrides = dict(common)
                if options.scenario is not None:
                    sim_overrides["scenario"] = options.scenario
                if options.seed is not None:
                    sim_overrides["seed"] = int(options.seed)
                kw = _node_kwargs(files, options.remaps, sim_overrides, context)
                clock = {"sim.rate": float(options.rate)} if options.rate > 0.0 else {}
                imu_kw = _node_kwargs(files, options.remaps, {**sim_overrides, **clock}, context)
                imu_sim = ImuSimNode(shared=shared, **imu_kw)
                nodes.append(imu_sim)
                nodes.append(GpsSimNode(shared=shared, **kw))
                sim_file = Path(tmp) / "sim_parameters.yaml"
                sim_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": sim_parameters(imu_sim.run)}}))
                files = [sim_file, *files]
            kw = _node_kwargs(files, options.remaps, common, context)
            nodes.append(InsNode(**kw))
            free_kw = _node_kwargs(files, options.remaps, {**common, "ins.free": True}, context)
            nodes.append(InsNode(namespace=FREE_NAMESPACE, **free_kw))
            nodes.append(FusionNode(**kw))
    except BaseException:
        for n in nodes:
            n.destroy_node()
        raise
    return nodes


def make_executor(kind: str = "lean", context: Context | None = None, period: float = 0.0) -> Executor:
    """The executor for the graph: ``lean`` (default), or rclpy's ``single`` or ``multi`` threaded.

    All the nodes' callbacks are Python and share one GIL, so threads add no
    parallelism, only hand-over cost: measured with Jazzy (rclpy 7.1) on this
    graph (paper_planar, 2 cores), the single-threaded executor used 40 % of a
    core and delivered every IMU sample; the multi-threaded one used 70 %, dropped
    10-15 % of the best-effort IMU samples at the subscribers and lost
    corrections. :class:`~insgps_ros.ros.executor.LeanExecutor` does the
    single-threaded executor's job at about half its cost per message. Each
    node's callbacks are mutually exclusive with all of them (rclpy's default
    callback group), as the components require. ``period`` (s) is the lean
    executor's shortest time between wake-ups (the nodes' ``spin_period``).
    """
    ctx = context if context is not None else rclpy.get_default_context()
    if kind == "lean":
        return LeanExecutor(context=ctx, period=period)
    if kind == "multi":
        return MultiThreadedExecutor(context=ctx)
    if kind == "single":
        return SingleThreadedExecutor(context=ctx)
    raise ValueError(f"executor must be lean, single or multi, got {kind!r}")


def _rate(text: str) -> float:
    try:
        rate = float(text)
    except ValueError:
        rate = math.nan
    if not rate > 0.0:
        raise argparse.ArgumentTypeError(f"rate must be a number > 0, got {text!r}")
    return rate


def _remap(text: str) -> str:
    if ":=" not in text or text.startswith(":=") or text.endswith(":="):
        raise argparse.ArgumentTypeError(f"remap must be FROM:=TO, got {text!r}")
    return text


def parse_args(argv: Sequence[str]) -> Options:
    """Options from the command line (without the program name and without ROS arguments)."""
    ap = argparse.ArgumentParser(
        prog="bringup",
        description="Start the insgps_ros graph in one process. "
        "ROS arguments after --ros-args apply to every node.",
    )
    ap.add_argument("--params", type=Path, metavar="FILE", help="ROS 2 parameter file (YAML)")
    ap.add_argument(
        "--no-sim", action="store_true", help="no simulators: real drivers or ros2 bag play --clock"
    )
    ap.add_argument("--scenario", help="simulated scenario (name in config/scenarios or a YAML path)")
    ap.add_argument("--seed", type=int, help="seed of the simulated sensor errors")
    ap.add_argument(
        "-r",
        "--remap",
        action="append",
        default=[],
        type=_remap,
        metavar="FROM:=TO",
        help="remap for every node (repeatable; also --remap=FROM:=TO, or --ros-args -r FROM:=TO)",
    )
    ap.add_argument("--use-sim-time", action="store_true", help="every node on /clock time")
    ap.add_argument(
        "--rate",
        type=_rate,
        default=0.0,
        metavar="R",
        help="simulate at R x real time on a /clock that imu_sim_node publishes (every node on it)",
    )
    ap.add_argument(
        "--executor",
        choices=("lean", "single", "multi"),
        default="lean",
        help="executor: lean (default; insgps_ros.ros.executor), or rclpy's single or multi threaded",
    )
    ns = ap.parse_args(list(argv))
    if ns.no_sim and (ns.scenario is not None or ns.seed is not None or ns.rate > 0.0):
        ap.error("--scenario, --seed and --rate need the simulators (drop --no-sim)")
    overrides: dict[str, Value] = {"use_sim_time": True} if ns.use_sim_time else {}
    return Options(
        params_file=ns.params,
        sim=not ns.no_sim,
        scenario=ns.scenario,
        seed=ns.seed,
        remaps=tuple(ns.remap),
        overrides=overrides,
        executor=ns.executor,
        rate=ns.rate,
    )


def _precheck(options: Options) -> None:
    """The parameter file read with the offline rules, for a one-line error before any node starts."""
    if options.params_file is None:
        return
    if not options.params_file.is_file():
        raise ParameterError(f"parameter file {options.params_file} not found")
    for node in params.ALL:
        params.load_params(options.params_file, node)


def main(args: list[str] | None = None) -> int:
    """``ros2 run insgps_ros bringup [--params FILE] [--no-sim] [--scenario S] [--seed N] [--remap A:=B]``."""
    argv = list(sys.argv if args is None else args) or ["bringup"]
    own_args, ros_args = split_ros_args(argv[1:])
    logger = rclpy.logging.get_logger("bringup")
    failed = init_ros("bringup", "bringup", argv[0], ros_args)
    if failed is not None:
        return failed
    executor: Executor | None = None
    nodes: list[Node] = []
    try:
        try:
            options = parse_args(own_args)
        except SystemExit as exc:  # --help (0), or a usage error argparse printed (2)
            return exc.code if isinstance(exc.code, int) else EXIT_BAD_PARAMETERS
        try:
            _precheck(options)
        except ParameterError as exc:
            logger.error(str(exc))
            return EXIT_BAD_PARAMETERS
        if options.sim and options.overrides.get("use_sim_time"):
            logger.warning("use_sim_time with the simulators: nothing moves until something publishes /clock")
        try:
            nodes = build_nodes(options)
        except ParameterError:  # the node has logged its line
            return EXIT_BAD_PARAMETERS
        period = max((n.spin_period for n in nodes if isinstance(n, ComponentNode)), default=0.0)
        executor = make_executor(options.executor, period=period)
        for n in nodes:
            executor.add_node(n)
        for n in nodes:  # every node was created: their start-up lines now (a bad parameter is one line)
            if isinstance(n, ComponentNode):
                n.announce()
        logger.info(f"started {', '.join(n.get_fully_qualified_name() for n in nodes)}")
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # Ctrl-C while the nodes were being created: rclpy reports the shut-down context as an error.
    finally:
        if executor is not None:
            executor.shutdown()
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
