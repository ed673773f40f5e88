"""The README against what the package does (issue 13): its parameter table is the schema's, its
commands are the tested ones, their outputs are ignored by git, and its Husky numbers are what
the documented command prints.

``test_live_user.py`` runs :data:`README_FUSION` and :data:`README_BRINGUP` as they are written.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from insgps_ros.graph.params import markdown_table

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HUSKY = ROOT.parent / "shared" / "data" / "husky_gps_imu"

#: README commands that the tests run as written (from the checkout, ``.venv`` made).
README_FUSION = (
    ".venv/bin/fusion_node --ros-args --params-file config/insgps_ros.yaml "
    "-p ins.mode:=internal -p initial_heading:=70.0"
)
README_BRINGUP = ".venv/bin/bringup --no-sim --remap /imu/data:=/xsens/imu"
README_HUSKY_REPLAY = (
    ".venv/bin/insgps replay ../shared/data/husky_gps_imu --out husky_out --params config/husky.yaml"
)
README_HUSKY_REPORT = ".venv/bin/insgps report husky_out"
COMMANDS = (README_FUSION, README_BRINGUP, README_HUSKY_REPLAY, README_HUSKY_REPORT)

TABLE_START = (
    "<!-- parameters: python -m insgps_ros.graph.params --markdown (test_readme.py holds them equal) -->"
)
TABLE_END = "<!-- end of the generated parameter table -->"


def _readme() -> str:
    return README.read_text()


def _shell_lines() -> list[str]:
    """Command lines of the README's ``sh`` code blocks, comments dropped."""
    lines, inside = [], False
    for line in _readme().splitlines():
        if line.startswith("```"):
            inside = line.strip() == "```sh" if not inside else False
            continue
        if inside and line.strip():
            lines.append(line.split("#")[0].strip())
    return lines


def test_the_parameter_table_is_the_schemas():
    text = _readme()
    assert TABLE_START in text and TABLE_END in text, "README: markers of the generated table"
    table = text.split(TABLE_START, 1)[1].split(TABLE_END, 1)[0].strip("\n") + "\n"
    hint = "README parameter table: paste python -m insgps_ros.graph.params --markdown"
    assert table == markdown_table(), hint


def test_the_commands_the_tests_run_are_in_the_readme():
    text = " ".join(_readme().split())
    for command in COMMANDS:
        assert command in text, f"README does not show the tested command: {command}"


def test_the_outputs_of_the_readme_commands_are_ignored_by_git():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    outs = set()
    for line in _shell_lines():
        argv = shlex.split(line)
        for flag in ("--out", "--out-dir"):
            if flag in argv and argv.index(flag) + 1 < len(argv):
                out = argv[argv.index(flag) + 1]
                if not out.startswith(("/", "~", "$")):
                    outs.add(out)
        if len(argv) >= 3 and argv[0].endswith("insgps") and argv[1] == "report":
            outs.add(argv[2].rstrip("/") + "_report")  # the report's default directory
    outs = {o for o in outs if not o.startswith(("/", "~", "$"))}
    assert "husky_out" in outs and "husky_out_report" in outs, outs
    for out in sorted(outs):
        res = subprocess.run(["git", "check-ignore", "-q", out], cwd=ROOT, capture_output=True, timeout=30)
        assert res.returncode == 0, f"{out} (written by a README command) is not in .gitignore"


def test_the_parameter_template_uses_no_node_sections():
    """rcl applies a node's own section after /** and -p: a key there could not be overridden with -p."""
    doc = yaml.safe_load((ROOT / "config" / "insgps_ros.yaml").read_text())
    assert list(doc) == ["/**"], list(doc)


@pytest.mark.skipif(not HUSKY.is_dir(), reason="shared/data/husky_gps_imu not present")
def test_the_husky_numbers_are_what_the_documented_command_prints(tmp_path, capsys):
    from insgps_ros.cli import main

    def argv(command: str) -> list[str]:
        args = shlex.split(command)[1:]
        out = []
        for a in args:
            if a.startswith("husky_out"):
                a = str(tmp_path / a)
            elif a.startswith(("../", "config/")):
                a = str((ROOT / a).resolve())
            out.append(a)
        return out

    assert main([*argv(README_HUSKY_REPLAY), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(argv(README_HUSKY_REPORT)) == 0
    printed = capsys.readouterr().out
    stats = json.loads(printed[: printed.rindex("}") + 1])["fused_vs_fixes"]
    text = " ".join(_readme().split())
    m = re.search(r"median ([0-9.]+) m, 95 % within ([0-9.]+) m, largest ([0-9.]+) m", text)
    assert m, "README: the husky numbers sentence"
    assert [float(g) for g in m.groups()] == [
        round(stats["median_h"], 2),
        round(stats["p95_h"], 2),
        round(stats["max_h"], 2),
    ], stats
    n = re.search(r"([0-9]+) of the ([0-9]+) fixes after alignment lie within their stated 3-sigma", text)
    assert n and int(n.group(2)) == stats["n"], stats
    assert int(n.group(1)) == round(stats["inside_3sigma"] * stats["n"]), stats
