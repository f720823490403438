"""The layers of docs/DESIGN.md, checked on the imports of every module (ast, nothing imported):

    1 messages and model   amb_msgs_py, amb_model, amb_kernel (the compiled per-sample kernel)
    2 numerical cores      amb_plant_sim, amb_sensors, amb_actuators, amb_controller (not node.py),
                           amb_hardware (the driver contract, calibration, safety, UDP transport)
    3 the pure closed loop amb_loop        |  ROS glue  amb_ros     (neither imports the other)
                           amb_hardware.sim, .emulator, .probe: the plant behind the contract
    4 node adapters        amb_<package>/node.py
    5 analysis             amb_analysis
    6 bringup and CLI      amb_bringup

A module imports only from lower layers or from its own package; no ROS below the ROS glue
and none in amb_loop or amb_hardware's pure modules (amb_msgs_py alone may use std_msgs and
rclpy.serialization: it defines the messages); no
private name (``_x``) of another package, in src or in the tests; no cycle between packages.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
ROS = {"rclpy", "std_msgs", "std_srvs", "rcl_interfaces", "diagnostic_msgs", "rosgraph_msgs",
       "builtin_interfaces", "lifecycle_msgs", "sensor_msgs", "geometry_msgs", "action_msgs"}
CORES = {"amb_plant_sim", "amb_sensors", "amb_actuators", "amb_controller", "amb_hardware"}
#: amb_hardware modules over the plant and other cores: pure, above the cores they compose
HARDWARE_ON_PLANT = {"amb_hardware.sim", "amb_hardware.emulator", "amb_hardware.probe"}
LAYER = {"amb_msgs_py": 1, "amb_model": 1, "amb_kernel": 1, "amb_loop": 3, "amb_ros": 3, "amb_analysis": 5,
         "amb_bringup": 6}


def layer_of(module: str) -> int:
    package = module.split(".")[0]
    if module in HARDWARE_ON_PLANT:
        return 3
    if package in CORES:
        return 4 if module.endswith(".node") else 2
    return LAYER[package]


def modules() -> dict[str, Path]:
    found = {}
    for path in sorted(SRC.glob("amb_*/**/*.py")):
        parts = path.relative_to(SRC).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        found[name] = path
    return found


MODULES = modules()
PACKAGES = {m.split(".")[0] for m in MODULES}


def imports(path: Path, module: str):
    """(imported module, names taken from it, line) for every import of a file, relative
    imports resolved; plus (module, attribute, line) for attributes read off imported modules."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, (), node.lineno
                aliases[alias.asname or alias.name.split(".")[0]] = (
                    alias.name if alias.asname else alias.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")
                parent = parent[:len(parent) - node.level + 1]
                base = ".".join(parent + ([base] if base else []))
            names = tuple(a.name for a in node.names)
            yield base, names, node.lineno
            for a in node.names:
                if f"{base}.{a.name}" in MODULES:
                    aliases[a.asname or a.name] = f"{base}.{a.name}"
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases):
            yield aliases[node.value.id], (node.attr,), node.lineno


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def violations():
    out = []
    edges = set()
    for module, path in MODULES.items():
        package, own = module.split(".")[0], layer_of(module)
        for target, names, line in imports(path, module):
            where = f"{path.relative_to(ROOT)}:{line}"
            top = target.split(".")[0]
            pure = package == "amb_loop" or module in HARDWARE_ON_PLANT
            if top in ROS and not (own >= 3 and not pure):
                allowed = package == "amb_msgs_py" and (top == "std_msgs"
                                                        or target == "rclpy.serialization")
                if not allowed:
                    out.append(f"{where}: {module} (layer {own}) imports ROS ({target})")
            if top not in PACKAGES or top == package:
                continue
            edges.add((package, top))
            other = layer_of(target) if target in MODULES else LAYER.get(top, 2)
            if other >= own:
                out.append(f"{where}: {module} (layer {own}) imports {target} (layer {other})")
            private = [n for n in names if _private(n)] + [
                p for p in target.split(".")[1:] if _private(p)]
            if private:
                out.append(f"{where}: {module} uses private {', '.join(private)} of {target}")
    return out, edges


def test_every_import_respects_the_layers():
    out, _ = violations()
    assert not out, "\n".join(out)


def test_no_cycle_between_packages():
    _, edges = violations()
    graph = {p: {b for a, b in edges if a == p} for p in PACKAGES}
    state = {}

    def visit(p, trail):
        state[p] = "open"
        for q in graph[p]:
            if state.get(q) == "open":
                pytest.fail("import cycle: " + " -> ".join(trail + [p, q]))
            if q not in state:
                visit(q, trail + [p])
        state[p] = "done"

    for p in sorted(PACKAGES):
        if p not in state:
            visit(p, [])


def test_tests_use_no_private_names_of_the_packages():
    out = []
    for path in sorted((ROOT / "tests").glob("*.py")):
        for target, names, line in imports(path, "tests." + path.stem):
            if target.split(".")[0] in PACKAGES:
                private = [n for n in names if _private(n)]
                if private:
                    out.append(f"{path.name}:{line}: {', '.join(private)} of {target}")
    assert not out, "\n".join(out)


def test_the_checker_sees_a_violation(tmp_path):
    """The walk finds what it must (a core importing rclpy, a private name, an upward import)."""
    bad = tmp_path / "bad.py"
    bad.write_text("import rclpy\nfrom amb_loop import sim\nfrom amb_model.config import _x\n"
                   "from amb_loop.sim import step_metrics\nsim._hidden\n")
    found = list(imports(bad, "amb_sensors.core"))
    assert ("rclpy", (), 1) in found and ("amb_model.config", ("_x",), 3) in found
    assert ("amb_loop.sim", ("_hidden",), 5) in found
    assert layer_of("amb_sensors.core") < layer_of("amb_loop.sim")
