"""Many bags at once (issue 5): ``insgps replay BAG... --out-dir DIR -j N`` and insgps_ros.batch."""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from insgps_ros.bag import BagReader
from insgps_ros.batch import (
    BAG_PARAMS,
    BagResult,
    BatchProgress,
    format_table,
    output_paths,
    replay_many,
    replay_one,
)
from insgps_ros.cli import main
from insgps_ros.graph.msgs import odom_from_msg
from insgps_ros.replay import simulate_bag


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    """Two short simulated bags (with their parameter files) and one that is not a bag."""
    d = tmp_path_factory.mktemp("bags")
    out = [simulate_bag("harbour_patrol", d / f"run{seed}", seed=seed, duration=25.0) for seed in (1, 2)]
    broken = d / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("not: [a, bag\n")
    return [*out, broken]


def _positions(bag: Path) -> np.ndarray:
    with BagReader(bag) as r:
        return np.array([odom_from_msg(m).position for _, _, m in r.messages(["/odometry/filtered"])])


def test_replay_many_in_parallel_reports_each_bag(bags, tmp_path):
    results = replay_many(bags, tmp_path / "out", BAG_PARAMS, jobs=2, show_progress=False)
    assert [Path(r.bag).name for r in results] == ["run1", "run2", "broken"]
    ok, bad = results[:2], results[2]
    for r in ok:
        assert r.status == "ok", r.error
        assert r.imu_samples == 2500 and r.fixes > 20 and 0 < r.fused <= r.fixes
        assert r.duration == pytest.approx(25.0, abs=0.05) and r.wall_time > 0 and r.realtime_factor > 1
        assert r.odometry > 1500 and Path(r.out).is_dir()
    assert bad.status == "error" and "broken" in bad.error and "\n" not in bad.error
    # A worker process computes what an in-process replay computes.
    single = replay_one(bags[0], tmp_path / "single", bags[0] / BAG_PARAMS)
    np.testing.assert_array_equal(_positions(tmp_path / "single"), _positions(Path(ok[0].out)))
    assert single.imu_samples == ok[0].imu_samples and single.fused == ok[0].fused

    table = format_table(results).splitlines()
    assert table[0].split()[:3] == ["bag", "IMU", "samples"]
    assert any(line.startswith("run1") and line.rstrip().endswith("ok") for line in table)
    assert any(line.startswith("broken") and "error:" in line for line in table)
    assert table[-1].startswith("total") and "2/3 ok" in table[-1]


def test_cli_out_dir_summary_table_and_json(bags, tmp_path, capsys):
    out = tmp_path / "cli"
    status = main(
        ["replay", *map(str, bags[:2]), "--out-dir", str(out), "-j", "2", "--bag-params", "--no-progress"]
    )
    assert status == 0
    text = capsys.readouterr().out
    assert "x real time" in text and "run1" in text and "run2" in text and "2/2 ok" in text
    doc = json.loads((out / "replay_summary.json").read_text())
    assert [b["status"] for b in doc["bags"]] == ["ok", "ok"] and doc["wall_time"] > 0
    assert all(b["realtime_factor"] > 1 for b in doc["bags"])
    # a failing bag does not stop the others; the exit status says that one failed
    status = main(
        ["replay", str(bags[0]), str(bags[2]), "--out-dir", str(tmp_path / "cli2"), "--no-progress"]
    )
    assert status == 1
    assert (tmp_path / "cli2" / "run1" / "metadata.yaml").is_file()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["replay", "{a}", "{b}", "--out", "{o}"], "--out-dir"),
        (["replay", "{a}", "{missing}", "--out-dir", "{o}"], "no such file"),
        (["replay", "{a}", "{a}", "--out-dir", "{o}"], "collide"),
        (["replay", "{a}", "--out-dir", "{o}", "-j", "0"], "-j"),
    ],
)
def test_cli_batch_errors_are_one_line(bags, tmp_path, capsys, argv, message):
    subs = {"a": bags[0], "b": bags[1], "missing": tmp_path / "missing", "o": tmp_path / "o"}
    assert main([a.format(**subs) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("insgps: error:") and message in err[0]


def test_output_paths(tmp_path):
    assert output_paths([tmp_path / "a", tmp_path / "x" / "b.mcap"], tmp_path / "o") == [
        tmp_path / "o" / "a",
        tmp_path / "o" / "b",
    ]
    with pytest.raises(ValueError, match="collide"):
        output_paths([tmp_path / "x" / "a", tmp_path / "y" / "a"], tmp_path / "o")
    with pytest.raises(ValueError, match="overwrite its input"):
        output_paths([tmp_path / "a"], tmp_path)


def test_progress_line_and_per_bag_lines():
    buf = io.StringIO()  # not a terminal: one line per finished bag
    p = BatchProgress([1000, 3000], stream=buf)
    p.update(0, 0.5)
    assert "0/2 bags" in p.line() and "running [50%]" in p.line()
    p.finished(0, BagResult("a", "o/a", imu_samples=1000, wall_time=0.5, duration=10.0))
    p.close()
    assert buf.getvalue().startswith("[1/2] a: ok in 0.5 s (2000 IMU samples/s)")
    assert "1/2 bags" in p.line()


def test_replay_one_reports_a_bug_as_an_error(bags, tmp_path, monkeypatch):
    import insgps_ros.replay as replay

    def broken(*args, **kwargs):
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(replay, "replay_bag", broken)
    r = replay_one(bags[0], tmp_path / "x")
    assert r.status == "error" and r.error.startswith("ZeroDivisionError: boom (test_batch.py:")
    shutil.rmtree(tmp_path / "x", ignore_errors=True)


# --------------------------------------------------------------------------- a Dask cluster


@pytest.fixture(scope="module")
def cluster():
    """A real Dask distributed cluster: a scheduler and 2 worker processes on this machine."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
    ) as c:
        yield c


def test_dask_cluster_replays_each_bag_as_local_processes_do(bags, tmp_path, cluster, capsys):
    """``--scheduler ADDRESS``: one task per bag on the cluster's workers, the same outputs, table and
    JSON as ``-j``; the broken bag is an error in its row and the others go on."""
    out = tmp_path / "dask"
    argv = ["replay", *map(str, bags), "--out-dir", str(out), "--bag-params", "--no-progress"]
    assert main([*argv, "--scheduler", cluster.scheduler_address]) == 1  # the broken bag failed
    text = capsys.readouterr().out
    assert "2/3 ok" in text and "run1" in text and "broken" in text
    doc = json.loads((out / "replay_summary.json").read_text())
    assert [b["status"] for b in doc["bags"]] == ["ok", "ok", "error"]
    assert "broken" in doc["bags"][2]["error"] and "\n" not in doc["bags"][2]["error"]
    local = replay_many(bags[:2], tmp_path / "local", BAG_PARAMS, jobs=2, show_progress=False)
    for r, b in zip(local, doc["bags"][:2], strict=True):
        assert b["imu_samples"] == r.imu_samples and b["fused"] == r.fused and b["odometry"] == r.odometry
        np.testing.assert_array_equal(_positions(Path(b["out"])), _positions(Path(r.out)))
    # progress reaches the client from the workers (a distributed.Queue), one line per bag off a tty
    buf = io.StringIO()
    replay_many(bags[:1], tmp_path / "dask2", BAG_PARAMS, stream=buf, scheduler=cluster.scheduler_address)
    assert buf.getvalue().startswith("[1/1] run1: ok in ")


def test_dask_scheduler_errors_are_one_line(bags, tmp_path, capsys):
    pytest.importorskip("distributed")
    a, o = str(bags[0]), str(tmp_path / "o")
    for argv, message in (
        (["replay", a, "--out-dir", o, "--scheduler", "tcp://127.0.0.1:9"], "cannot reach the Dask"),
        (["replay", a, "--out-dir", o, "-j", "2", "--scheduler", "tcp://127.0.0.1:9"], "-j does not apply"),
        (["replay", a, "--out", o, "--scheduler", "tcp://127.0.0.1:9"], "needs --out-dir"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("insgps: error:") and message in err[0], err
