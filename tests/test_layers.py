"""The package's layers: a module imports only from its own layer or those below (lazy imports too).

Lowest first. A new module or package must be placed here; an import that goes up a layer fails with
the file and line, which is where the design went wrong (move the code down, or pass it in).
"""

import ast
from pathlib import Path

import handplan

LAYERS = [
    # the ground every layer stands on: errors, files and formats of output, units, the stop signals
    {"handplan", "errors", "files", "layout", "geometry", "jsonable", "outputs", "progress", "stopping", "yamlfile",
     "rate", "argtypes", "executor"},
    {"objects"},  # object profiles
    {"sim"},  # the pymunk planar hand and its parameters
    {"data"},  # file formats, datasets, paths
    {"hardware"},  # the Hand protocol and its hands (sim, real), the one episode loop, servo bus, vision
    {"emulator"},  # the servo emulator, its synthetic camera and reset: production code below never imports it
    {"scenario", "scenario_start"},
    {"collection"},  # autonomous data collection on any hand
    {"dynamics"},  # learned transition models (the sim prior collects sim data)
    {"failure"},  # failure classifiers and the gate
    {"control", "planners"},
    {"viz"},
    {"bench", "envs"},
    {"calibration"},  # fits the sim to real paths, scored by the evaluation protocol
    {"commands"},
    {"cli"},
]
ROOT = Path(handplan.__file__).parent


def layer_of(unit: str) -> int:
    for i, names in enumerate(LAYERS):
        if unit in names:
            return i
    raise AssertionError(f"handplan.{unit} is in no layer: add it to tests/test_layers.py::LAYERS")


def unit_of_module(path: Path) -> str:
    rel = path.relative_to(ROOT).parts
    if len(rel) > 1:
        return rel[0]
    return "handplan" if rel[0] == "__init__.py" else rel[0].removesuffix(".py")


def imported_units(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for name in names:
            parts = name.split(".")
            if parts[0] == "handplan":
                yield node.lineno, parts[1] if len(parts) > 1 else "handplan"


def upward_imports() -> list[str]:
    found = []
    for path in sorted(ROOT.rglob("*.py")):
        unit = unit_of_module(path)
        here = layer_of(unit)
        for line, target in imported_units(ast.parse(path.read_text(), str(path))):
            if target != unit and layer_of(target) > here:
                found.append(f"{path.relative_to(ROOT.parent)}:{line}: {unit} (layer {here}) imports {target} "
                             f"(layer {layer_of(target)})")
    return found


def test_no_module_imports_from_a_layer_above_its_own():
    assert upward_imports() == []


#: inside hardware, lowest first: the safety limits, then the servo side and the eyes (neither sees the
#: other), then the hands, the episode loop and the procedures that drive them
HARDWARE_LAYERS = [{"safety"}, {"servos", "vision"}]


def hardware_unit(path: Path) -> str:
    rel = path.relative_to(ROOT / "hardware").parts
    return rel[0].removesuffix(".py")


def hardware_imports(tree: ast.AST):
    """(line, the hardware unit) of every import of a module inside handplan.hardware."""
    for node in ast.walk(tree):
        names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0
                 else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
        for name in names:
            parts = name.split(".")
            if parts[:2] == ["handplan", "hardware"] and len(parts) > 2:
                yield node.lineno, parts[2]
            elif isinstance(node, ast.ImportFrom) and parts == ["handplan", "hardware"]:
                for alias in node.names:
                    yield node.lineno, alias.name


def test_inside_hardware_the_servos_and_the_vision_import_only_the_safety_layer_and_themselves():
    def rank(unit):
        return next((i for i, names in enumerate(HARDWARE_LAYERS) if unit in names), len(HARDWARE_LAYERS))

    found = []
    for path in sorted((ROOT / "hardware").rglob("*.py")):
        unit = hardware_unit(path)
        for line, target in hardware_imports(ast.parse(path.read_text(), str(path))):
            if target != unit and rank(target) >= rank(unit) and rank(unit) < len(HARDWARE_LAYERS):
                found.append(f"{path.relative_to(ROOT.parent)}:{line}: hardware.{unit} imports hardware.{target}")
    assert found == []


def test_every_package_and_module_has_a_layer():
    units = {unit_of_module(p) for p in ROOT.rglob("*.py")}
    for unit in units:
        layer_of(unit)


def test_the_check_sees_a_lazy_upward_import():
    tree = ast.parse("def f():\n    from handplan.commands import track\n")
    assert [(2, "commands")] == list(imported_units(tree)) and layer_of("commands") > layer_of("data")


def test_the_library_names_its_parameters_and_only_commands_name_flags():
    """A library error names the parameter (`workers`); the CLI shows the flag it came from
    (`--workers`, handplan.cli), so the library reads right when called from Python too."""
    flagged = []
    for path in sorted(ROOT.rglob("*.py")):
        if unit_of_module(path) in ("commands", "cli", "argtypes"):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")).endswith("Error")
                    and node.args and isinstance(node.args[0], ast.Constant)
                    and str(node.args[0].value).startswith("--")):
                flagged.append(f"{path.relative_to(ROOT.parent)}:{node.lineno}: {node.args[0].value}")
    assert not flagged, "\n".join(flagged)
