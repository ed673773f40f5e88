"""``colcon build`` of the package, as a ROS user builds it, and its nodes run the way ``ros2 run`` runs them.

A workspace in a temporary directory gets a copy of this checkout as
``src/insgps_ros`` and is built with colcon (from this venv), once plainly and
once with ``--symlink-install``. Then the installed layout is checked, and the
installed executables are started in the environment of the generated
``install/local_setup.sh``, found as ``ros2 run insgps_ros NAME`` finds them:
``<get_package_prefix("insgps_ros")>/lib/insgps_ros/NAME``. After the plain
build the source copy is deleted, so that the install must stand alone.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("ament_index_python")

from live import NodeProcess

pytestmark = pytest.mark.live  # node processes over DDS: make test runs these alone

ROOT = Path(__file__).resolve().parents[1]
COLCON = Path(sys.executable).parent / "colcon"
#: Not copied into the workspace: VCS, venvs, build outputs, caches, benchmark bags.
IGNORE = shutil.ignore_patterns(
    ".git", ".venv*", "build", "install", "log", "results", "out", "*.egg-info", "__pycache__", ".*_cache"
)
#: ``ros2 run PACKAGE EXECUTABLE [ARGS]`` without the ROS CLI (ros2run's lookup: the package
#: prefix from the ament index, then the executable in ``lib/PACKAGE``).
ROS2_RUN = """\
import os
import sys

from ament_index_python.packages import get_package_prefix

package, executable, *args = sys.argv[1:]
path = os.path.join(get_package_prefix(package), "lib", package, executable)
if not (os.path.isfile(path) and os.access(path, os.X_OK)):
    sys.exit(f"ros2 run: no executable {executable} in {os.path.dirname(path)}")
os.execv(path, [path, *args])
"""
TIMEOUT = 120.0


def console_scripts() -> list[str]:
    """Names of setup.py's console scripts (read with ast)."""
    for node in ast.walk(ast.parse((ROOT / "setup.py").read_text())):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    assert isinstance(value, ast.List)
                    return [str(ast.literal_eval(e)).split("=")[0].strip() for e in value.elts]
    raise AssertionError("setup.py has no console_scripts")


@dataclass(frozen=True)
class Workspace:
    root: Path
    symlink: bool

    @property
    def install(self) -> Path:
        return self.root / "install"

    @property
    def prefix(self) -> Path:
        """The package's install prefix (colcon's default isolated layout)."""
        return self.install / "insgps_ros"

    def command(self, *argv: str) -> list[str]:
        """``argv`` run in the environment of ``install/local_setup.sh`` (sourced by ``sh``)."""
        return ["sh", "-c", '. "$0/local_setup.sh" && exec "$@"', str(self.install), *argv]

    def ros2_run(self, executable: str, *args: str) -> list[str]:
        """``ros2 run insgps_ros EXECUTABLE ARGS`` in the workspace's environment."""
        return self.command(sys.executable, str(self.root / "ros2_run.py"), "insgps_ros", executable, *args)


def _clean_env() -> dict[str, str]:
    """This environment without any ROS overlay: only what local_setup.sh adds counts."""
    env = dict(os.environ)
    for var in ("AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "PYTHONPATH", "CMAKE_PREFIX_PATH"):
        env.pop(var, None)
    return env


@pytest.fixture(scope="module", params=["install", "symlink-install"])
def workspace(request, tmp_path_factory) -> Workspace:
    if not COLCON.exists():
        pytest.skip(f"no colcon in {COLCON.parent} (requirements-dev.txt)")
    symlink = request.param == "symlink-install"
    root = tmp_path_factory.mktemp(request.param)
    shutil.copytree(ROOT, root / "src" / "insgps_ros", ignore=IGNORE, symlinks=True)
    (root / "ros2_run.py").write_text(ROS2_RUN)
    cmd = [str(COLCON), "--log-base", str(root / "log"), "build", "--base-paths", str(root / "src")]
    cmd += ["--build-base", str(root / "build"), "--install-base", str(root / "install")]
    if symlink:
        cmd.append("--symlink-install")
    res = subprocess.run(cmd, cwd=root, env=_clean_env(), capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Finished <<< insgps_ros" in res.stdout, res.stdout
    if not symlink:  # the install must not need the sources
        shutil.rmtree(root / "src")
        shutil.rmtree(root / "build")
    return Workspace(root, symlink)


def _run(ws: Workspace, argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        argv, cwd=ws.root, env=_clean_env(), capture_output=True, text=True, timeout=TIMEOUT
    )


def test_installed_layout_is_what_ros2_run_resolves(workspace):
    prefix = workspace.prefix
    lib = prefix / "lib" / "insgps_ros"
    scripts = console_scripts()
    assert {"imu_sim_node", "gps_sim_node", "ins_node", "fusion_node", "bringup", "insgps"} <= set(scripts)
    for name in scripts:
        path = lib / name
        assert path.is_file() and os.access(path, os.X_OK), f"{path} missing or not executable"
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "insgps_ros").is_file()
    share = prefix / "share" / "insgps_ros"
    assert (share / "package.xml").read_text() == (ROOT / "package.xml").read_text()
    for pattern in ("*.yaml", "scenarios/*.yaml"):
        expected = sorted(p.name for p in (ROOT / "config").glob(pattern))
        assert expected and sorted(p.name for p in (share / "config").glob(pattern)) == expected, pattern
    for p in (share / "config").rglob("*.yaml"):
        assert p.is_symlink() == workspace.symlink, p
        if workspace.symlink:  # into the workspace's sources, never this checkout
            assert p.resolve().is_relative_to(workspace.root / "src"), p.resolve()


def test_installed_package_and_its_config_are_the_ones_used(workspace):
    code = (
        "import ament_index_python.packages as a, insgps_ros, insgps_ros.paths as p;"
        "print(a.get_package_prefix('insgps_ros')); print(insgps_ros.__file__); print(p.config_dir())"
    )
    res = _run(workspace, workspace.command(sys.executable, "-c", code))
    assert res.returncode == 0, res.stdout + res.stderr
    prefix, module, config = (Path(line) for line in res.stdout.split())
    assert prefix == workspace.prefix
    if workspace.symlink:  # the sources, through the build directory's links
        assert module.resolve() == workspace.root / "src" / "insgps_ros" / "insgps_ros" / "__init__.py"
        assert config.resolve() == workspace.root / "src" / "insgps_ros" / "config"
    else:
        assert module.is_relative_to(workspace.prefix / "lib"), module
        assert config == workspace.prefix / "share" / "insgps_ros" / "config"


def test_installed_fusion_node_rejects_a_bad_parameter_in_one_line(workspace, domain_id):
    argv = workspace.ros2_run("fusion_node", "--ros-args", "-p", "gnss.default_sigma_h:=-1.0")
    with NodeProcess("fusion_node", command=argv, domain_id=domain_id, env={}, cwd=workspace.root) as node:
        status = node.wait(TIMEOUT)
    lines = [line for line in node.stderr.splitlines() if line.strip()]
    assert status == 2, node.output()
    assert len(lines) == 1 and "gnss.default_sigma_h" in lines[0], node.output()


def test_installed_imu_sim_node_finds_its_scenarios(workspace, domain_id):
    argv = workspace.ros2_run("imu_sim_node", "--ros-args", "-p", "scenario:=paper_planar")
    with NodeProcess("imu_sim_node", command=argv, domain_id=domain_id, cwd=workspace.root) as node:
        assert node.wait_for_text("scenario 'paper_planar'", TIMEOUT), node.output()
        assert node.alive, node.output()
        assert node.interrupt() == 0, node.output()
    assert "Traceback" not in node.stderr
