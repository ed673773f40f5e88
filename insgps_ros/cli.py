"""``insgps``: the command line without ROS (DESIGN.md section 6).

Subcommands are registered with :func:`command`: one function that adds the
arguments to its subparser, one that runs it and returns the exit status.
Adding ``simulate``, ``replay`` or ``report`` is one more pair of functions::

    def _simulate_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("scenario")
        p.add_argument("--out", required=True, type=Path)

    @command("simulate", "simulate a scenario into a rosbag2 MCAP bag", _simulate_args)
    def cmd_simulate(args: argparse.Namespace) -> int:
        ...
        return 0

A handler reports unusable input by raising :class:`CliError` (or letting an
``OSError`` through): :func:`main` prints one line ``insgps: error: ...`` on
stderr and returns 2, without a traceback. Heavy imports belong inside the
handlers, so ``insgps --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

__all__ = ["COMMANDS", "CliError", "Command", "build_parser", "command", "main"]

PROG = "insgps"

#: Exit status for unusable input or environment (argparse uses the same for bad usage).
EXIT_USAGE = 2
#: Python packages of the offline host that ROS does not provide (nor package.xml: no rosdep keys).
OFFLINE_PACKAGES = ("rosbags", "mcap", "mcap_ros2", "matplotlib")
#: Exit status of a replay that ran to the end and fused nothing (the reason is its last line).
EXIT_NOTHING_FUSED = 1


class CliError(Exception):
    """A user-facing error: its message is printed as one line, exit status 2."""


@dataclass(frozen=True)
class Command:
    """A registered subcommand.

    Attributes
    ----------
    name : str
        Subcommand name.
    help : str
        One-line description for ``insgps --help``.
    add_arguments : callable
        Adds the subcommand's arguments to its parser.
    run : callable
        Runs the subcommand with the parsed arguments, returns the exit status.
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


#: Registered subcommands by name, in registration order.
COMMANDS: dict[str, Command] = {}


def command(
    name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None]
) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    """Decorator registering ``run(args) -> int`` as subcommand ``name``."""

    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        if name in COMMANDS:
            raise ValueError(f"subcommand {name!r} registered twice")
        COMMANDS[name] = Command(name, help, add_arguments, run)
        return run

    return register


def _writable_dir(path: Path) -> Path:
    """Create ``path`` if needed and check a file can be written there; CliError otherwise."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise CliError(f"output path {str(path)!r} exists and is not a directory") from None
    except OSError as e:
        raise CliError(f"cannot create output directory {str(path)!r}: {e.strerror or e}") from None
    probe = path / ".insgps_write_test"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise CliError(f"output directory {str(path)!r} is not writable: {e.strerror or e}") from None
    return path


# ------------------------------------------------------------------------------------------------
# demo
# ------------------------------------------------------------------------------------------------
def _demo_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="DIR",
        help="output directory for the figures and summary.json (created if missing)",
    )
    p.add_argument(
        "--scenario",
        action="append",
        metavar="NAME",
        default=None,
        help="scenario name (config/scenarios/NAME.yaml) or YAML path; repeat for several "
        "(default: all paper scenarios and harbour_patrol)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor errors (default: 0)")
    p.add_argument(
        "--no-live", action="store_true", help="offline replays only (no live bringup run over DDS)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


@command("demo", "the paper's scenarios end to end: figures and summary.json", _demo_args)
def cmd_demo(args: argparse.Namespace) -> int:
    """``insgps demo --out DIR [--scenario NAME ...] [--seed N]``."""
    from insgps_ros.demo import DEMO_SCENARIOS, run_demo
    from insgps_ros.sim.scenario import load_scenario

    names = tuple(args.scenario) if args.scenario else DEMO_SCENARIOS
    for name in names:  # every name checked before the directory is touched or any work starts
        try:
            load_scenario(name)
        except FileNotFoundError as e:
            raise CliError(str(e)) from None
        except (ValueError, TypeError, KeyError) as e:
            raise CliError(f"invalid scenario {name!r}: {e}") from None
    out = _writable_dir(args.out)
    from insgps_ros.demo import LIVE_SCENARIOS

    live = () if args.no_live else LIVE_SCENARIOS
    try:
        run_demo(out, names, seed=args.seed, show_progress=not args.no_progress, live=live)
    except RuntimeError as e:
        raise CliError(str(e)) from None
    return 0


# ------------------------------------------------------------------------------------------------
# simulate
# ------------------------------------------------------------------------------------------------
def _outage(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"outage must be START:END in s, got {text!r}") from None
    if not b > a:
        raise argparse.ArgumentTypeError(f"outage end must be after its start, got {text!r}")
    return a, b


def _simulate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario name (config/scenarios/NAME.yaml) or YAML path")
    p.add_argument("--out", required=True, type=Path, metavar="BAG", help="bag directory to create")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor errors (default: 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="override the scenario duration")
    p.add_argument(
        "--outage",
        type=_outage,
        action="append",
        default=[],
        metavar="START:END",
        help="add a GNSS outage, s (repeatable)",
    )
    p.add_argument("--compress", action="store_true", help="zstd-compress the MCAP chunks")


@command(
    "simulate", "simulate a scenario into a rosbag2 MCAP bag (/imu/data, /gps/fix, truth)", _simulate_args
)
def cmd_simulate(args: argparse.Namespace) -> int:
    """``insgps simulate SCENARIO --out BAG [--seed N] [--duration S] [--outage START:END]``."""
    from insgps_ros.bag import BagError
    from insgps_ros.replay import SIM_PARAMS_FILE, simulate_bag

    try:
        out = simulate_bag(
            args.scenario, args.out, args.seed, args.duration, tuple(args.outage), args.compress
        )
    except FileNotFoundError as e:
        raise CliError(str(e)) from None
    except BagError as e:
        raise CliError(str(e)) from None
    print(f"wrote {out} and the matching parameters {out / SIM_PARAMS_FILE}")
    return 0


# ------------------------------------------------------------------------------------------------
# replay
# ------------------------------------------------------------------------------------------------
def _replay_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "bag",
        type=Path,
        nargs="+",
        help="recorded rosbag2 directory (MCAP) with the IMU and GNSS topics; several with --out-dir",
    )
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", type=Path, metavar="BAG", help="output bag directory to create (one input bag)")
    out.add_argument(
        "--out-dir",
        type=Path,
        metavar="DIR",
        help="replay every BAG into DIR/<bag name>, in parallel processes, and print a summary table",
    )
    p.add_argument(
        "-j",
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="with --out-dir: bags replayed at once (default: the number of CPUs)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="with --out-dir: one task per bag on a Dask distributed cluster (tcp://HOST:8786); "
        "bags and DIR on storage the workers share",
    )
    params = p.add_mutually_exclusive_group()
    params.add_argument(
        "--params", type=Path, default=None, metavar="FILE", help="ROS 2 parameter file (YAML)"
    )
    params.add_argument(
        "--bag-params",
        action="store_true",
        help="use each bag's own insgps_params.yaml (written by insgps simulate) where there is one",
    )
    p.add_argument(
        "--latency",
        type=float,
        default=0.0,
        metavar="S",
        help="delay of /ins/reset and /ins/imu_bias (closed-loop test), s",
    )
    p.add_argument("--drop-every", type=int, default=0, metavar="N", help="lose every N-th correction (test)")
    p.add_argument(
        "--smooth",
        action="store_true",
        help="also write /odometry/smoothed and /gps/smoothed (forward-backward RTS smoother)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


@command("replay", "run the INS, free-INS and fusion nodes' logic over a recorded bag", _replay_args)
def cmd_replay(args: argparse.Namespace) -> int:
    """``insgps replay BAG --out BAG [--params FILE.yaml] [--smooth]``, or ``BAG... --out-dir DIR -j N``."""
    from insgps_ros.bag import BagError
    from insgps_ros.graph.params import ParameterError
    from insgps_ros.progress import Progress
    from insgps_ros.replay import Loop, replay_bag

    def log(level: int, line: str) -> None:
        if level > 0:
            print(f"{PROG}: {'warning' if level == 1 else 'error'}: {line}", file=sys.stderr)

    if args.out_dir is not None:
        return _replay_many(args)
    if len(args.bag) > 1:
        raise CliError(f"{len(args.bag)} bags given with --out: use --out-dir DIR for several bags")
    if args.scheduler is not None:
        raise CliError("--scheduler needs --out-dir DIR (one task per bag on the cluster)")
    args.bag = args.bag[0]
    if args.bag_params:
        own = args.bag / "insgps_params.yaml"
        args.params = own if own.is_file() else None
    try:
        with Progress(1.0, args.bag.name, enabled=not args.no_progress) as progress:
            summary = replay_bag(
                args.bag,
                args.out,
                args.params,
                Loop(args.latency, args.drop_every),
                progress,
                log,
                smooth=args.smooth,
            )
    except (BagError, ParameterError) as e:
        raise CliError(str(e)) from None
    for w in summary.warnings:
        if w != f"nothing fused: {summary.not_fused}":
            print(f"{PROG}: warning: {w}", file=sys.stderr)
    rate = summary.imu_samples / max(summary.wall_time, 1e-9)
    n_odom = summary.written.get("/odometry/filtered", 0)
    print(
        f"{summary.output}: {summary.imu_samples} IMU samples, {summary.fixes} fixes ({summary.fixes_fused} "
        f"fused) in {summary.wall_time:.1f} s ({rate:.0f} samples/s); /odometry/filtered: {n_odom} messages"
    )
    if args.smooth:
        n_smoothed = summary.written.get("/odometry/smoothed", 0)
        print(f"smoother: {summary.smoothing_time:.1f} s of these; /odometry/smoothed: {n_smoothed} messages")
    if summary.interrupted:
        print(
            f"{PROG}: interrupted: {summary.output} is closed and holds what was processed", file=sys.stderr
        )
        return 130
    if summary.not_fused is not None:
        # One line, last: why the output holds no solution (what /diagnostics said meanwhile).
        print(f"{PROG}: warning: nothing fused: {summary.not_fused}", file=sys.stderr)
        return EXIT_NOTHING_FUSED
    return 0


def _replay_many(args: argparse.Namespace) -> int:
    """``insgps replay BAG... --out-dir DIR [-j N]``: parallel replays, a summary table and JSON."""
    import time

    from insgps_ros.batch import BAG_PARAMS, ClusterError, format_table, replay_many, write_summary

    if args.jobs is not None and args.jobs < 1:
        raise CliError(f"-j must be at least 1, got {args.jobs}")
    if args.jobs is not None and args.scheduler is not None:
        raise CliError("-j does not apply with --scheduler: the cluster's workers set how many run at once")
    for bag in args.bag:  # every input checked before any work starts
        if not bag.exists():
            raise CliError(f"{bag}: no such file or directory")
    if args.params is not None and not args.params.is_file():
        raise CliError(f"cannot read parameter file {args.params}")
    out_dir = _writable_dir(args.out_dir)
    params = BAG_PARAMS if args.bag_params else args.params
    extra = {"smooth": True} if getattr(args, "smooth", False) else {}
    t0 = time.perf_counter()
    try:
        results = replay_many(
            args.bag,
            out_dir,
            params,
            args.jobs,
            args.latency,
            args.drop_every,
            show_progress=not args.no_progress,
            scheduler=args.scheduler,
            **extra,
        )
    except (ValueError, ClusterError) as e:
        raise CliError(str(e)) from None
    wall = time.perf_counter() - t0
    print(format_table(results))
    write_summary(results, out_dir / "replay_summary.json", wall)
    samples = sum(r.imu_samples for r in results if r.status == "ok")
    print(
        f"{len(results)} bags in {wall:.1f} s ({samples / max(wall, 1e-9):,.0f} IMU samples/s); "
        f"summary in {out_dir / 'replay_summary.json'}"
    )
    for r in results:
        for w in r.warnings:
            print(f"{PROG}: warning: {r.bag}: {w}", file=sys.stderr)
    if any(r.status in ("interrupted", "cancelled") for r in results):
        return 130
    return 0 if all(r.status == "ok" for r in results) else 1


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------
def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", type=Path, help="output bag of insgps replay")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="directory for the figures (default: BAG_report)",
    )
    p.add_argument(
        "--params",
        type=Path,
        default=None,
        metavar="FILE",
        help="parameter file of the replay (for gnss.lever_arm; default: the one replay left in BAG)",
    )


@command("report", "error statistics against /ground_truth/odom when present, and figures", _report_args)
def cmd_report(args: argparse.Namespace) -> int:
    """``insgps report BAG [--out DIR]``."""
    import json

    from insgps_ros.bag import BagError
    from insgps_ros.graph.params import ParameterError, load_params
    from insgps_ros.replay import SIM_PARAMS_FILE
    from insgps_ros.report import report_bag

    try:
        # The replay leaves the parameters it ran with next to its output: the lever arm and the
        # GNSS topic then match without --params (the datum comes from the bag's /datum).
        own = args.bag / SIM_PARAMS_FILE if args.bag.is_dir() else None
        use_own = args.params is None and own is not None and own.is_file()
        values = load_params(own if use_own else args.params)
        out = _writable_dir(args.out or args.bag.with_name(args.bag.name + "_report"))
        lever = values["gnss.lever_arm"]
        stats = report_bag(args.bag, out, lever, gnss_topic=str(values["gnss_topic"]))  # type: ignore[arg-type]
    except (BagError, ParameterError, ValueError) as e:
        raise CliError(str(e)) from None
    rows = {k: v for k, v in stats.items() if isinstance(v, dict) and "rms_h" in v}
    if "fused_vs_fixes" in stats:
        rows["fused_vs_fixes"] = stats["fused_vs_fixes"]
    print(json.dumps(rows, indent=2) if rows else "no /ground_truth/odom and no fused output: figures only")
    print(f"figures in {out}")
    return 0


# ------------------------------------------------------------------------------------------------
# reindex
# ------------------------------------------------------------------------------------------------
def _reindex_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "bag", type=Path, help="rosbag2 MCAP directory (or .mcap file) whose writer did not finish it"
    )


@command(
    "reindex",
    "rebuild the MCAP summary and metadata.yaml of a bag whose writer was killed (ros2 bag reindex)",
    _reindex_args,
)
def cmd_reindex(args: argparse.Namespace) -> int:
    """``insgps reindex BAG``: one line per MCAP file, and the metadata.yaml written."""
    from insgps_ros.bag import BagError
    from insgps_ros.bag.reindex import reindex

    try:
        done = reindex(args.bag)
    except BagError as e:
        raise CliError(str(e)) from None
    for r in done:
        print(r.line())
    if args.bag.is_dir():
        print(f"wrote {args.bag / 'metadata.yaml'}")
    return 0


# ------------------------------------------------------------------------------------------------
# record
# ------------------------------------------------------------------------------------------------
def _record_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("topics", nargs="*", metavar="TOPIC", help="topics to record (or --all)")
    p.add_argument("--out", required=True, type=Path, metavar="BAG", help="bag directory to create")
    p.add_argument(
        "--all", action="store_true", help="every topic on the graph (but /rosout, /parameter_events)"
    )
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument(
        "--idle",
        type=float,
        default=None,
        metavar="S",
        help="stop once every topic was received and nothing came for S seconds",
    )
    p.add_argument("--use-sim-time", action="store_true", help="log times on /clock")


@command("record", "record topics of the live graph into a rosbag2 MCAP bag (ros2 bag record)", _record_args)
def cmd_record(args: argparse.Namespace) -> int:
    """``insgps record TOPIC... --out BAG [--duration S] [--idle S]``."""
    from insgps_ros.bag import BagError

    if bool(args.topics) == args.all:
        raise CliError("give the topics to record, or --all")
    try:
        from insgps_ros.ros.record import record
    except ImportError as e:
        raise CliError(f"insgps record needs rclpy (ROS 2 Jazzy): {e}") from None
    ros_args = [*args.ros_args, *(["-p", "use_sim_time:=true"] if args.use_sim_time else [])]
    try:
        counts = record(args.out, args.topics, args.duration, args.idle, ros_args)
    except BagError as e:
        raise CliError(str(e)) from None
    missing = [t for t in args.topics if not counts.get(t)]
    print(f"{args.out}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
    if missing:
        print(f"{PROG}: warning: nothing received on {', '.join(missing)}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------------------
# play
# ------------------------------------------------------------------------------------------------
def _play_args(p: argparse.ArgumentParser) -> None:
    # Values are checked by the handler (insgps_ros.playback), so that a bad one is one line.
    p.add_argument("bag", type=Path, help="rosbag2 directory (MCAP or SQLite3) or .mcap file; put it first")
    p.add_argument(
        "-r", "--rate", default="1", metavar="R", help="speed: R times the recorded rate (default: 1)"
    )
    p.add_argument(
        "--clock",
        nargs="?",
        const="default",
        default=None,
        metavar="HZ",
        help="publish /clock (rosgraph_msgs/Clock, bag time) at HZ of wall time, from before the "
        "first message on (default HZ: 100), for nodes with use_sim_time",
    )
    p.add_argument(
        "-l", "--loop", action="store_true", help="start over at the end (time jumps back), until Ctrl-C"
    )
    p.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="play only these topics")
    p.add_argument(
        "--remap",
        action="append",
        default=[],
        metavar="FROM:=TO",
        help="publish topic FROM as TO (repeatable; --remap A:=B or --remap=A:=B)",
    )
    p.add_argument("--delay", default="0", metavar="S", help="wait S seconds before the first message")
    p.add_argument(
        "--wait-for-subscribers",
        action="store_true",
        help="before the first message, wait until every published topic has a subscriber "
        "(at most --wait-timeout), so nothing is lost to discovery",
    )
    p.add_argument(
        "--wait-timeout", default="30", metavar="S", help="limit of --wait-for-subscribers, s (default: 30)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress line")


def _seconds(text: str, what: str, positive: bool = False) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and (value > 0.0 if positive else value >= 0.0)):
        raise CliError(f"{what} must be a number {'> 0' if positive else '>= 0'}, got {text!r}")
    return value


@command("play", "publish a bag's topics over ROS 2 in time, with their recorded QoS", _play_args)
def cmd_play(args: argparse.Namespace) -> int:
    """``insgps play BAG [--rate R] [--clock [HZ]] [--loop] [--topics T ...] [--remap FROM:=TO] ...``."""
    from insgps_ros.bag import BagError
    from insgps_ros.playback import DEFAULT_CLOCK_HZ, PlayError, PlayOptions, parse_rate, parse_remap

    try:
        clock_hz = 0.0
        if args.clock is not None:
            clock_hz = DEFAULT_CLOCK_HZ if args.clock == "default" else _seconds(args.clock, "--clock", True)
        options = PlayOptions(
            rate=parse_rate(args.rate),
            clock_hz=clock_hz,
            loop=args.loop,
            topics=tuple(args.topics),
            remaps=tuple(parse_remap(r) for r in args.remap),
            delay=_seconds(args.delay, "--delay"),
            wait_for_subscribers=args.wait_for_subscribers,
            wait_timeout=_seconds(args.wait_timeout, "--wait-timeout", True),
            progress=not args.no_progress,
            ros_args=tuple(args.ros_args),
        )
        if not args.bag.exists():
            raise CliError(f"{args.bag}: no such file or directory")
        try:
            from insgps_ros.ros.play import play
        except ImportError as e:
            raise CliError(f"insgps play needs rclpy (ROS 2 Jazzy): {e}") from None
        return play(args.bag, options)
    except (BagError, PlayError) as e:
        raise CliError(str(e)) from None


# ------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The ``insgps`` parser with one subparser per registered command."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="Loosely coupled INS/GNSS fusion for marine vessels, without ROS."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _error(message: str) -> int:
    line = " ".join(str(message).split())  # exactly one line
    print(f"{PROG}: error: {line}", file=sys.stderr)
    return EXIT_USAGE


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``insgps`` with ``argv`` (``sys.argv[1:]`` by default); return the exit status.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name.

    Returns
    -------
    int
        0 on success, 2 for bad usage or unusable input/output (one line on
        stderr), 130 when interrupted (``play``: 0, as ``ros2 bag play``).
    """
    parser = build_parser()
    from insgps_ros.ros.args import split_ros_args

    plain, ros_args = split_ros_args(sys.argv[1:] if argv is None else list(argv))
    try:
        args = parser.parse_args(plain)
    except SystemExit as e:  # --help (0) or a usage error (2, argparse printed the reason)
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    if ros_args and args.command not in ("play", "record"):
        return _error(f"ROS arguments (--ros-args {' '.join(ros_args)}) are for insgps play and record only")
    args.ros_args = ros_args
    try:
        return int(args._run(args))
    except CliError as e:
        return _error(str(e))
    except ModuleNotFoundError as e:
        missing = (e.name or "").split(".")[0]
        if missing not in OFFLINE_PACKAGES:
            raise
        return _error(
            f"insgps {args.command} needs the Python package {missing!r}, which is not installed: "
            "pip install rosbags mcap (no rosdep key has them: after rosdep install, "
            "pip install -r requirements.txt)"
        )
    except OSError as e:
        where = f" {e.filename!r}" if getattr(e, "filename", None) else ""
        return _error(f"{e.strerror or e}{where}")
    except KeyboardInterrupt:
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
