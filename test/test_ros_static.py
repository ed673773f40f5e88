"""Static checks of the rclpy layer (``insgps_ros/ros``), which cannot run here (no rclpy).

The node modules import rclpy at top level, so they are read with ``ast``,
never imported. ``insgps_ros.ros.schema`` is rclpy-free and is tested directly.
Covered: console scripts, ``package.xml`` against the ROS imports, parameter
files against the declared parameters, the parameters each node declares, and
``make lint``'s mypy run when ``.venv-lint`` exists.
"""

from __future__ import annotations

import array
import ast
import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from insgps_ros.graph import params
from insgps_ros.graph.msgs import MsgTypes
from insgps_ros.graph.params import ParameterError
from insgps_ros.ros import schema

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "insgps_ros"
ROS_DIR = PKG / "ros"
#: Node module -> the schema node name it must host.
NODE_MODULES = {
    "imu_sim_node": params.IMU_SIM,
    "gps_sim_node": params.GPS_SIM,
    "ins_node": params.INS,
    "fusion_node": params.FUSION,
}
EXPECTED_SCRIPTS = {
    "insgps": "insgps_ros.cli:main",
    "imu_sim_node": "insgps_ros.ros.imu_sim_node:main",
    "gps_sim_node": "insgps_ros.ros.gps_sim_node:main",
    "ins_node": "insgps_ros.ros.ins_node:main",
    "fusion_node": "insgps_ros.ros.fusion_node:main",
    "bringup": "insgps_ros.ros.bringup:main",
}
#: Python packages that come from ROS rather than PyPI (by exact name).
ROS_PACKAGES_EXACT = {
    "rclpy",
    "builtin_interfaces",
    "rcl_interfaces",
    "tf2_ros",
    "tf2_py",
    "rosidl_runtime_py",
}


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _module_path(module: str) -> Path:
    path = ROOT / Path(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def _console_scripts() -> dict[str, str]:
    """``name -> module:function`` from setup.py's ``entry_points``, read with ast."""
    for node in ast.walk(_tree(ROOT / "setup.py")):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values, strict=True):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    assert isinstance(value, ast.List)
                    out = {}
                    for elt in value.elts:
                        assert isinstance(elt, ast.Constant) and isinstance(elt.value, str)
                        name, target = (s.strip() for s in elt.value.split("=", 1))
                        out[name] = target
                    return out
    raise AssertionError("setup.py has no console_scripts")


def _is_ros_package(name: str) -> bool:
    return name in ROS_PACKAGES_EXACT or name.endswith(("_msgs", "_srvs", "_interfaces"))


def _imported_top_level(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def _param_files() -> list[Path]:
    return sorted((ROOT / "config").glob("*.yaml"))


# ------------------------------------------------------------------------------ console scripts


def test_console_scripts_are_the_expected_ones():
    scripts = _console_scripts()
    for name, target in EXPECTED_SCRIPTS.items():
        assert scripts.get(name) == target, f"setup.py console script {name!r}"


@pytest.mark.parametrize("name", sorted(EXPECTED_SCRIPTS))
def test_console_script_resolves_to_a_function(name):
    module, func = _console_scripts()[name].split(":")
    path = _module_path(module)
    assert path.is_file(), f"{name}: no module file {path}"
    defs = {n.name: n for n in _tree(path).body if isinstance(n, ast.FunctionDef)}
    assert func in defs, f"{name}: {module} defines no top-level function {func}()"
    if not module.startswith("insgps_ros.ros."):
        # Not an rclpy host: it must also import and be callable here.
        mod = __import__(module, fromlist=[func])
        assert callable(getattr(mod, func))


def test_node_mains_take_args_and_ros_modules_run_as_scripts():
    for stem in [*NODE_MODULES, "bringup"]:
        tree = _tree(ROS_DIR / f"{stem}.py")
        main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
        assert [a.arg for a in main.args.args] == ["args"], f"{stem}.main(args=None)"
        assert len(main.args.defaults) == 1
        guards = [n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
        assert guards, f"{stem}: no `if __name__ == '__main__'`"


# ------------------------------------------------------------------------------ package.xml


def test_package_xml_is_format_3_and_names_every_ros_import():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    for tag in ("name", "version", "description", "maintainer", "license"):
        assert (root.findtext(tag) or "").strip(), f"package.xml: <{tag}> missing"
    assert root.findtext("name") == "insgps_ros"
    assert root.findtext("export/build_type") == "ament_python"
    deps = {
        (e.text or "").strip()
        for tag in ("depend", "exec_depend", "build_export_depend")
        for e in root.iter(tag)
    }
    imported = {name for path in PKG.rglob("*.py") for name in _imported_top_level(path)}
    # msgs.MsgTypes.from_rclpy imports the message packages by name (importlib).
    imported |= {name.split("/")[0] for name in MsgTypes.NAMES.values()}
    ros = {name for name in imported if _is_ros_package(name)}
    assert {"rclpy", "sensor_msgs", "nav_msgs", "diagnostic_msgs", "rcl_interfaces"} <= ros
    assert sorted(ros - deps) == [], "ROS packages imported but not in package.xml"


def test_only_insgps_ros_ros_imports_rclpy():
    for path in PKG.rglob("*.py"):
        if ROS_DIR in path.parents or path.parent == ROS_DIR:
            continue
        ros = {n for n in _imported_top_level(path) if _is_ros_package(n)}
        assert not ros, (
            f"{path.relative_to(ROOT)} imports {sorted(ros)}: only insgps_ros/ros may (DESIGN.md 2)"
        )


def test_schema_module_needs_no_rclpy():
    assert not {n for n in _imported_top_level(ROS_DIR / "schema.py") if _is_ros_package(n)}


# ------------------------------------------------------------------------------ parameter files


def _section_node(section: str) -> str | None:
    """The node a parameter-file section is for (None: every node)."""
    last = str(section).rstrip("/").split("/")[-1]
    return None if last in ("**", "*", "") else last


def test_there_are_parameter_files():
    assert _param_files(), "config/*.yaml: no ROS parameter file"


@pytest.mark.parametrize("path", _param_files(), ids=lambda p: p.name)
def test_parameter_file_keys_are_declared(path):
    doc = yaml.safe_load(path.read_text())
    assert isinstance(doc, dict) and doc, f"{path.name}: not a ROS 2 parameter file"
    names = {p.name for p in params.PARAMETERS}
    for section, body in doc.items():
        assert isinstance(body, dict) and "ros__parameters" in body, f"{path.name}: {section!r}"
        node = _section_node(section)
        declared = names if node is None else {p.name for p in params.declared(node)}
        if node is not None:
            assert declared, f"{path.name}: section {section!r} is for no node of this package"
        keys = set(params.flatten(body["ros__parameters"])) - set(params.ROS_BUILTIN)
        assert sorted(keys - declared) == [], f"{path.name}: {section!r} keys its node does not declare"
    for node in params.ALL:
        params.load_params(path, node)  # the offline rules: types and values


# ------------------------------------------------------------------------------ declared parameters


@pytest.mark.parametrize("node", params.ALL)
def test_schema_specs_are_exactly_the_declared_parameters(node):
    specs = schema.specs(node)
    assert [s.name for s in specs] == [p.name for p in params.declared(node)]
    for s, p in zip(specs, params.declared(node), strict=True):
        assert s.description.startswith(p.description) and s.description
        expected = {
            "bool": "BOOL",
            "int": "INTEGER",
            "float": "DOUBLE",
            "str": "STRING",
            "float[]": "DOUBLE_ARRAY",
        }
        assert s.ros_type == expected[p.type_name], s.name
        # rclpy cannot infer a type from [] (it guesses BYTE_ARRAY): declared by type.
        assert s.by_type == (p.default == []), s.name
        if isinstance(p.default, float) and math.isnan(p.default):
            assert s.ros_type == "DOUBLE"


def test_datum_is_a_double_array_declared_by_type():
    datum = schema.spec_of("datum")
    assert datum is not None and datum.ros_type == "DOUBLE_ARRAY" and datum.by_type


def test_specs_of_an_unknown_node_is_an_error():
    with pytest.raises(ValueError, match="no parameters"):
        schema.specs("fusion")


def _class_init(tree: ast.Module) -> tuple[ast.ClassDef, ast.FunctionDef]:
    classes = [n for n in tree.body if isinstance(n, ast.ClassDef)]
    assert len(classes) == 1, "one node class per module"
    init = next(n for n in classes[0].body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    return classes[0], init


@pytest.mark.parametrize("stem", sorted(NODE_MODULES))
def test_node_module_hosts_its_schema_node(stem):
    """The node class is a ComponentNode created with its schema name (which declares params.declared)."""
    tree = _tree(ROS_DIR / f"{stem}.py")
    # Module-level imports, also those inside the ``with quiet_interrupt():`` block.
    top = [m for n in tree.body for m in (n.body if isinstance(n, ast.With) else [n])]
    from_params = {
        alias.asname or alias.name: alias.name
        for n in top
        if isinstance(n, ast.ImportFrom) and n.module == "insgps_ros.graph.params"
        for alias in n.names
    }
    cls, init = _class_init(tree)
    assert [ast.unparse(b) for b in cls.bases] == ["ComponentNode"], f"{stem}: base class"
    supers = [
        n for n in ast.walk(init) if isinstance(n, ast.Call) and ast.unparse(n.func) == "super().__init__"
    ]
    assert len(supers) == 1 and supers[0].args, f"{stem}: super().__init__(NODE_NAME, ...)"
    arg = supers[0].args[0]
    if isinstance(arg, ast.Constant):
        name = arg.value
    else:
        assert isinstance(arg, ast.Name) and arg.id in from_params, f"{stem}: node name not from params"
        name = getattr(params, from_params[arg.id])
    assert name == NODE_MODULES[stem] == stem


def test_parameters_are_declared_in_one_place_from_the_schema():
    """Only common.declare_parameters calls declare_parameter, once per schema spec of the node."""
    for path in ROS_DIR.glob("*.py"):
        calls = [
            n
            for n in ast.walk(_tree(path))
            if isinstance(n, ast.Call)
            and isinstance(n.func, ast.Attribute)
            and n.func.attr in ("declare_parameter", "declare_parameters")
        ]
        if path.name != "common.py":
            assert not calls, f"{path.name} declares parameters itself"
    tree = _tree(ROS_DIR / "common.py")
    func = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "declare_parameters")
    loops = [n for n in ast.walk(func) if isinstance(n, ast.For)]
    assert any(ast.unparse(loop.iter) == "schema.specs(node_name)" for loop in loops)
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "ComponentNode")
    assert "declare_parameters(self, node_name)" in ast.unparse(cls)


# ------------------------------------------------------------------------------ schema rules


def test_read_promotes_and_validates_like_the_offline_reader():
    raw = {
        "init.levelling_time": 2.0,
        "datum": array.array("d", [59.0, 10.0, 0.0]),  # rclpy returns arrays for DOUBLE_ARRAY
        "initial_heading": None,  # uninitialised -> default
    }
    values = schema.read(params.FUSION, raw)
    assert values["datum"] == [59.0, 10.0, 0.0]
    assert math.isnan(values["initial_heading"])
    assert values["ins.mode"] == "external"
    assert set(values) == {p.name for p in params.PARAMETERS}
    assert schema.promote(schema.spec_of("init.levelling_time"), 2) == 2.0
    assert schema.promote(schema.spec_of("datum"), [59, 10, 0]) == [59.0, 10.0, 0.0]
    assert schema.promote(schema.spec_of("seed"), 3) == 3
    assert schema.promote(schema.spec_of("ins.free"), 1) == 1  # not a bool: left for check_value
    with pytest.raises(ParameterError, match=r"gnss\.default_sigma_h"):
        schema.read(params.FUSION, {"gnss.default_sigma_h": -1.0})
    with pytest.raises(ParameterError, match=r"ins\.mode"):
        schema.read(params.FUSION, {"ins.mode": "sideways"})


def test_unknown_parameters_are_named_and_ros_owned_ones_accepted():
    schema.check_known(["use_sim_time", "qos_overrides./imu/data.subscription.depth", "imu_topic", "seed"])
    with pytest.raises(ParameterError, match=r"unknown parameter 'imu\.grde'"):
        schema.check_known(["imu_topic", "imu.grde"])


def test_typed_accessors():
    values = schema.read(params.INS, {})
    assert schema.as_float(values, "ins.buffer_length") == float(
        params.load_params(None)["ins.buffer_length"]
    )
    assert schema.as_bool(values, "ins.free") is False
    assert schema.as_str(values, "imu_topic") == "/imu/data"
    assert schema.as_int(values, "seed") == 0
    with pytest.raises(TypeError):
        schema.as_float(values, "imu_topic")


# ------------------------------------------------------------------------------ make lint's mypy


def test_mypy_of_the_rclpy_layer():
    """``make lint``'s mypy: insgps_ros/ros against the real Jazzy rclpy of this venv (pyproject's config)."""
    pytest.importorskip("mypy")
    pytest.importorskip("rclpy")
    res = subprocess.run(
        [sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Success" in res.stdout
