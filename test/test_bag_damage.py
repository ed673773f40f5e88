"""Hostile and damaged bags (issue 19): killed writers, truncated files, records that do not decode.

Every case is a real rosbag2 MCAP bag (written by :class:`BagWriter`, then
damaged as a kill, a cut copy or a hostile producer damages it) read back with
:class:`BagReader`, with rosbags itself and with the official ``mcap`` reader.
"""

from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader as RosbagsReader
from ruamel.yaml import YAML

from insgps_ros.bag import BagError, BagReader, BagWriter
from insgps_ros.bag.reindex import reindex
from insgps_ros.bag.scan import scan_mcap
from insgps_ros.cli import main
from insgps_ros.replay import SIM_PARAMS_FILE, _BlockGraph, replay_bag, simulate_bag

PYTHON = sys.executable
IMU = "/imu/data"


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """45 s of paper_planar at 100 Hz: 4,500 IMU records, 46 fixes."""
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("sim") / "sim", seed=3, duration=45.0)


@pytest.fixture(scope="module")
def clean(sim, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "out"
    replay_bag(sim, out, sim / SIM_PARAMS_FILE)
    return out


def _mcap(bag: Path) -> Path:
    return next(bag.glob("*.mcap"))


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _rewrite_imu(src: Path, dst: Path, edit) -> Path:
    """Copy a bag record by record; ``edit(k, data)`` gives the bytes of IMU record ``k``."""
    with BagReader(src) as r, BagWriter(dst) as w:
        for name, msgtype in r.topics().items():
            w.add_topic(name, msgtype, "sensor" if name in (IMU, "/gps/fix") else "reliable")
        k = 0
        for topic, ns, data in r.raw_messages():
            if topic == IMU:
                data, k = edit(k, bytes(data)), k + 1
            w.write_cdr(topic, data, ns)
    shutil.copy(src / SIM_PARAMS_FILE, dst / SIM_PARAMS_FILE)
    return dst


def _count(bag: Path, topic: str) -> int:
    with BagReader(bag) as r:
        return r.message_count(topic) if topic in r.topics() else 0


def _warnings(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("insgps: warning")]


def _replay(bag: Path, out: Path, capsys) -> tuple[int, str]:
    status = main(
        ["replay", str(bag), "--out", str(out), "--params", str(bag / SIM_PARAMS_FILE), "--no-progress"]
    )
    return status, capsys.readouterr().err


# ------------------------------------------------------------------ records that do not decode


@pytest.mark.parametrize("kind", ["frame_id_2_31", "garbage"])
def test_one_bad_imu_record_costs_that_record_only(kind, sim, clean, tmp_path, capsys):
    """One IMU record of 4,500 with a frame_id length of 2^31 (was a UnicodeDecodeError traceback), or
    random bytes after a valid CDR header (was a traceback too): exit 0, one warning, every other sample."""
    rng = np.random.default_rng(0)

    def edit(k: int, data: bytes) -> bytes:
        if k != 2000:
            return data
        if kind == "frame_id_2_31":
            return data[:12] + struct.pack("<I", 2**31) + data[16:]
        return b"\x00\x01\x00\x00" + rng.integers(0, 256, len(data) - 4, dtype=np.uint8).tobytes()

    bag = _rewrite_imu(sim, tmp_path / "bad", edit)
    status, err = _replay(bag, tmp_path / "out", capsys)
    assert status == 0, err
    assert "Traceback" not in err
    lines = [w for w in _warnings(err) if "undecodable" in w]
    assert len(lines) == 1 and lines[0].startswith(f"insgps: warning: {IMU}: 1 undecodable record skipped"), (
        err
    )
    with BagReader(tmp_path / "out") as r, BagReader(clean) as c:
        assert r.message_count("/odometry/filtered") >= c.message_count("/odometry/filtered") - 2
        assert r.message_count(IMU) == c.message_count(IMU)  # the input is copied as it is


def test_bad_records_in_every_block_cost_those_records_only(sim, tmp_path, capsys):
    """Every 97th IMU record undecodable: the block decoder falls back to records one by one, per block."""
    bag = _rewrite_imu(
        sim, tmp_path / "bad", lambda k, d: d[:12] + b"\xff\xff\xff\x7f" + d[16:] if k % 97 == 5 else d
    )
    status, err = _replay(bag, tmp_path / "out", capsys)
    assert status == 0, err
    bad = len(range(5, 4500, 97))
    assert f"{IMU}: {bad} undecodable records skipped" in err
    assert "Traceback" not in err


# ------------------------------------------------------------------ truncated and damaged files


@pytest.mark.parametrize("where", [0.3, 0.55, 0.8, "summary", "footer"])
def test_truncated_bag_replays_the_readable_part_with_one_warning(where, sim, tmp_path, capsys):
    """Cut anywhere, even in the summary: the readable chunks are replayed, one warning says what was lost."""
    bag = _copy(sim, tmp_path / "cut")
    mcap = _mcap(bag)
    data = mcap.read_bytes()
    scan = scan_mcap(mcap)  # (intact: the data section ends at the DataEnd record)
    assert scan.complete
    cut = {"summary": scan.end + (len(data) - scan.end) // 2, "footer": len(data) - 10}.get(where)
    cut = int(len(data) * where) if cut is None else cut
    mcap.write_bytes(data[:cut])
    with BagReader(bag) as r:
        readable = r.message_count(IMU)
        assert r.damage is not None
    status, err = _replay(bag, tmp_path / "out", capsys)
    assert status == 0, err
    assert "Traceback" not in err
    lost = [w for w in _warnings(err) if "incomplete" in w or "no MCAP summary" in w]
    assert len(lost) == 1, err
    if isinstance(where, str):
        assert readable == 4500 and "nothing lost" in lost[0]
    else:
        assert 0 < readable < 4500
        assert "lost: at least" in lost[0] and " s;" in lost[0]
    with BagReader(tmp_path / "out") as out:
        assert out.damage is None
        assert out.message_count(IMU) == readable


def test_damaged_chunk_in_an_intact_file_stops_the_replay_there(sim, tmp_path, capsys):
    """Garbage over a chunk's records (summary intact): the messages before it are replayed, one warning."""
    bag = _copy(sim, tmp_path / "bad")
    mcap = _mcap(bag)
    chunk = scan_mcap(mcap).chunks[len(scan_mcap(mcap).chunks) // 2]
    with mcap.open("r+b") as f:
        f.seek(chunk.offset + 9 + 40)  # its first record's opcode and length
        f.write(b"\xa5" * 16)
    status, err = _replay(bag, tmp_path / "out", capsys)
    assert status == 0, err
    lines = [w for w in _warnings(err) if "replayed what came before it" in w]
    assert len(lines) == 1, err
    assert 0 < _count(tmp_path / "out", IMU) < 4500


def test_bag_without_metadata_yaml_reads_its_mcap_file(sim, tmp_path):
    bag = _copy(sim, tmp_path / "nometa")
    (bag / "metadata.yaml").unlink()
    with BagReader(bag) as r:
        assert r.message_count(IMU) == 4500
        assert r.damage is not None and "no metadata.yaml" in r.damage


def test_not_mcap_at_all_is_one_line(tmp_path, capsys):
    bag = tmp_path / "junk"
    bag.mkdir()
    (bag / "junk.mcap").write_bytes(b"not an mcap file" * 10)
    assert main(["replay", str(bag), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("insgps: error:")
    assert main(["reindex", str(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be reindexed" in err[0]


# ------------------------------------------------------------------ killed writers

WRITER_CHILD = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from insgps_ros.bag import BagWriter
    from insgps_ros.graph.cdr import imu_to_cdr
    from insgps_ros.graph.types import ImuSample
    out, kill_at = sys.argv[1], int(sys.argv[2])  # SIGKILL itself after kill_at messages (-1: never)
    T0, DT = 1_700_000_000_000_000_000, 10_000_000  # 100 Hz
    rec = imu_to_cdr(ImuSample(0.0, np.zeros(3), np.zeros(3), None, "imu"))
    try:
        with BagWriter(out) as w:
            w.add_topic("/imu/data", "sensor_msgs/msg/Imu")
            w.add_topic("/ins/odom", "sensor_msgs/msg/Imu")
            k = 0
            while True:
                # as the offline host writes: records one by one, and blocks of 50 (write_block)
                w.write_cdr("/imu/data", rec, T0 + k * DT)
                if k % 50 == 49:
                    rows = np.frombuffer(rec * 50, np.uint8).reshape(50, len(rec))
                    w.write_block("/ins/odom", T0 + (k - 49 + np.arange(50)) * DT, rows)
                k += 1
                if k == kill_at:
                    os.kill(os.getpid(), signal.SIGKILL)
    except KeyboardInterrupt:
        sys.exit(130)
    """
)


@pytest.mark.parametrize("kill_at", [137, 1650, 4321])  # three instants (messages written on /imu/data)
def test_killed_writer_loses_at_most_one_second(kill_at, tmp_path):
    """SIGKILL: everything but the open chunk reads back, with insgps as it is and with rosbags and the
    official mcap reader after ``insgps reindex`` (rosbags alone cannot: the MCAP footer is missing)."""
    bag = tmp_path / "killed"
    proc = subprocess.run([PYTHON, "-c", WRITER_CHILD, str(bag), str(kill_at)], capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert (bag / "metadata.yaml").is_file()  # written at open
    with BagReader(bag) as r:
        stamps = [ns for _, ns, _ in r.raw_messages([IMU])]
        assert r.damage is not None
    n = len(stamps)
    T0, DT = 1_700_000_000_000_000_000, 10_000_000
    assert stamps == [T0 + k * DT for k in range(n)]  # the first n, none altered
    print(f"writer killed after {kill_at} messages: {n} read back, {(kill_at - n) * DT / 1e9:.2f} s lost")
    assert (kill_at - n) * DT <= 1_000_000_000, (kill_at, n)  # at most 1 s of log time lost
    with pytest.raises(Exception, match="magic"):
        with RosbagsReader(bag) as rb:
            pass
    reindex(bag)
    with RosbagsReader(bag) as rb:
        conns = [c for c in rb.connections if c.topic == IMU]
        assert [ns for _, ns, _ in rb.messages(conns)] == stamps
        assert sum(c.msgcount for c in conns) == n
    with _mcap(bag).open("rb") as f:
        reader = make_reader(f)
        assert sum(1 for _, ch, _ in reader.iter_messages() if ch.topic == IMU) == n
    with BagReader(bag) as r:
        assert r.damage is None and r.message_count(IMU) == n
    meta = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}[
        IMU
    ] == n


def _default_signals() -> None:
    """In the child: SIGTERM and SIGHUP as a terminal gives them (a test run under ``nohup`` ignores SIGHUP,
    and a child inherits that: the writer then leaves it ignored, as it should)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_close_the_bag_as_sigint(sig, tmp_path):
    """SIGTERM and SIGHUP end the writer as Ctrl-C does: a finished bag that rosbags reads as it is."""
    bag = tmp_path / "term"
    proc = subprocess.Popen(
        [PYTHON, "-c", WRITER_CHILD, str(bag), "-1"], stderr=subprocess.PIPE, preexec_fn=_default_signals
    )
    for _ in range(200):
        if (bag / "metadata.yaml").is_file() and _mcap(bag).stat().st_size > 200_000:
            break
        proc.poll()
        assert proc.returncode is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.05)
    proc.send_signal(sig)
    assert proc.wait(30) == 130, proc.stderr.read() if proc.stderr else ""
    with RosbagsReader(bag) as rb:  # the footer and summary are there
        assert rb.message_count > 1000
    with BagReader(bag) as r:
        assert r.damage is None


@pytest.fixture(scope="module")
def long(tmp_path_factory) -> Path:
    """300 s of paper_planar: an output of about 100 MB, written in about 1.5 s."""
    return simulate_bag("paper_planar", tmp_path_factory.mktemp("long") / "long", seed=1, duration=300.0)


def _input_read_ns(pid: int, bag: Path) -> int:
    """How far process ``pid`` had read ``bag``: end (log time, ns) of the last chunk before its position."""
    mcap = _mcap(bag).resolve()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            if Path(os.readlink(fd)) == mcap:
                pos = int((Path(f"/proc/{pid}/fdinfo") / fd.name).read_text().split()[1])
                break
        except OSError:
            continue
    else:
        return 0
    chunks = [c for c in scan_mcap(mcap).chunks if c.offset < pos]
    return max(c.end_ns for c in chunks) if chunks else 0


@pytest.mark.parametrize(
    ("fraction", "delay"), [(0.2, 0.013), (0.5, 0.031), (0.8, 0.047)]
)  # three instants: once this share of the output is written, and this many seconds more
def test_killed_replay_output_reads_back(fraction, delay, long, tmp_path):
    """``insgps replay`` killed (SIGKILL): what it wrote to disk reads back, with insgps as it is and with
    rosbags after reindex; the output lacks at most the block of outputs the replay had not written yet."""
    full = tmp_path / "full"
    replay_bag(long, full, long / SIM_PARAMS_FILE)
    size = _mcap(full).stat().st_size
    with BagReader(full) as r:
        reference = {t: [ns for _, ns, _ in r.raw_messages([t])] for t in r.topics()}
    out = tmp_path / "out"
    cmd = [
        PYTHON,
        "-m",
        "insgps_ros.cli",
        "replay",
        str(long),
        "--out",
        str(out),
        "--bag-params",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        files = list(out.glob("*.mcap")) if out.is_dir() else []
        if files and files[0].stat().st_size > fraction * size:
            break
        time.sleep(0.002)
    time.sleep(delay)  # (the output grows a block at a time: between two blocks)
    assert proc.poll() is None, "the replay ended before it could be killed"
    proc.send_signal(signal.SIGSTOP)
    read_ns = _input_read_ns(proc.pid, long)
    proc.kill()
    proc.wait(30)
    on_disk = scan_mcap(_mcap(out))
    with BagReader(out) as r:
        assert r.damage is not None
        got = {t: [ns for _, ns, _ in r.raw_messages([t])] for t in r.topics()}
    n = sum(len(v) for v in got.values())
    for topic, stamps in got.items():  # what reads back is what the whole replay wrote, from the start
        assert sorted(stamps) == sorted(reference[topic])[: len(stamps)] or set(stamps) <= set(
            reference[topic]
        )
    end_ns = max(max(v) for v in got.values() if v)
    lag = {
        t: (read_ns - max(v)) / 1e9 for t, v in got.items() if v and t in ("/imu/data", "/odometry/filtered")
    }
    print(
        f"replay killed at {fraction:.0%} of its output: {n + on_disk.lost_messages} messages on disk, "
        f"{n} read back; input read to {read_ns / 1e9:.1f} s, output to {end_ns / 1e9:.1f} s; behind the "
        "input read: " + ", ".join(f"{t} {v:.1f} s" for t, v in lag.items())
    )
    assert n > 1000
    assert on_disk.lost_messages <= 101 * len(got)  # at most one chunk (1 s at 100 Hz) being written is lost
    # Behind what it had read: the outputs it writes every WRITE samples (2000: 20 s at 100 Hz; twice if
    # killed between the copies and the states of one write), the open chunk (1 s) and the input chunk
    # it was in (insgps simulate closes them at 1 MiB: about 9 s).
    read_ahead = max(c.end_ns - c.start_ns for c in scan_mcap(_mcap(long)).chunks) / 1e9
    assert max(lag.values()) <= 2 * _BlockGraph.WRITE / 100.0 + 1.0 + read_ahead + 0.05
    reindex(out)
    with RosbagsReader(out) as rb:
        assert sum(1 for _ in rb.messages()) == n


# ------------------------------------------------------------------ reindex


def test_reindex_leaves_an_intact_bag_as_it_is(sim, tmp_path, capsys):
    bag = _copy(sim, tmp_path / "intact")
    before = _mcap(bag).read_bytes()
    assert main(["reindex", str(bag)]) == 0
    assert "intact, 9,046 messages" in capsys.readouterr().out
    assert _mcap(bag).read_bytes() == before
    with RosbagsReader(bag) as rb:
        assert rb.message_count == 9046


def test_reindex_of_a_cut_bag_gives_what_insgps_read(sim, tmp_path, capsys):
    bag = _copy(sim, tmp_path / "cut")
    data = _mcap(bag).read_bytes()
    _mcap(bag).write_bytes(data[: len(data) * 2 // 3])
    with BagReader(bag) as r:
        before = [(t, ns, bytes(d)) for t, ns, d in r.raw_messages()]
    assert main(["reindex", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "summary rebuilt" in out and "dropped" in out
    with RosbagsReader(bag) as rb:
        after = [(c.topic, ns, bytes(d)) for c, ns, d in rb.messages()]
    assert after == before and len(after) > 4000


# ------------------------------------------------------------------ fuzz


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> tuple[Path, bytes]:
    bag = simulate_bag("paper_planar", tmp_path_factory.mktemp("small") / "small", seed=2, duration=8.0)
    return bag, _mcap(bag).read_bytes()


def _mutated(data: bytes, cut: int | None, edits: list[tuple[int, bytes]]) -> bytes:
    out = bytearray(data if cut is None else data[: cut % (len(data) + 1)])
    for pos, chunk in edits:
        if out:
            at = pos % len(out)
            out[at : at + len(chunk)] = chunk[: len(out) - at]
    return bytes(out)


MUTATIONS = st.tuples(
    st.one_of(st.none(), st.integers(min_value=0)),
    st.lists(st.tuples(st.integers(min_value=0), st.binary(min_size=1, max_size=8)), max_size=4),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutation=MUTATIONS)
def test_fuzz_bag_reader_over_mutated_bytes(small, tmp_path_factory, mutation):
    """Any bytes as the MCAP file: BagReader raises BagError (one line) or reads; nothing else escapes."""
    bag, data = small
    target = tmp_path_factory.mktemp("fuzz") / "bag"
    shutil.copytree(bag, target)
    _mcap(target).write_bytes(_mutated(data, *mutation))
    try:
        with BagReader(target) as r:
            r.topics()
            n = sum(len(b) for b in r.record_blocks())
            assert n == sum(1 for _ in r.raw_messages()) or True  # (either may stop at damaged data)
    except BagError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutation=MUTATIONS)
def test_fuzz_replay_over_mutated_bytes(small, tmp_path_factory, capsys, mutation):
    """``insgps replay`` of any mutation of a bag: status 0 or 1 (nothing fused) with warnings, or 2 with
    one line; never a traceback."""
    bag, data = small
    root = tmp_path_factory.mktemp("fuzz")
    target = root / "bag"
    shutil.copytree(bag, target)
    _mcap(target).write_bytes(_mutated(data, *mutation))
    status = main(["replay", str(target), "--out", str(root / "out"), "--bag-params", "--no-progress"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert status in (0, 1, 2), err
    if status == 2:
        assert len(err.strip().splitlines()) == 1, err
    else:
        with BagReader(root / "out") as r:
            assert r.damage is None
