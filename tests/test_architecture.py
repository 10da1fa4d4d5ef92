"""The layer rules of docs/architecture.md, read from the code's own imports (every one, a function's
lazy import included): no import runs from a layer up to a layer above it, torch is imported only on the
model's side, the light layers import neither torch nor LeRobot, and the commands do not import each other.
Nothing is imported to check it: the source is parsed, so a rule broken anywhere fails here in a second."""

import ast
import functools
from pathlib import Path

from lerobot_densetact.cli.main import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "lerobot_densetact"
SHIM = "lerobot_robot_densetact"

# docs/architecture.md, "Which folder holds what": the layers from 7 at the top down to 1, each with its units
# (a subpackage or a module of the package, or the discovery shim). A unit imports only units of lower layers.
LAYERS = [
    ("commands and the discovery shim", {"cli", SHIM}),
    ("the layer gate policy", {"policies.layer_gate"}),
    ("the processor step policies call", {"processor"}),
    ("the streaming detector, evaluation", {"detector", "eval"}),
    ("LeRobot adapters", {"policies", "robots", "teleoperators"}),
    ("datasets, the camera, the simulator", {"data", "cameras", "sim"}),
    ("signal processing, the trial, a Hub reference", {"tactile", "protocol", "hub"}),
    ("names", {"kinematics", "constants", "errors", "recording", "windows"}),
]
# The model's side: the only modules that import torch (a module, or a package and everything in it).
TORCH = ("cli", "processor", "detector", "eval", "policies", "data.reader", "tactile.wrench")
# Plain numpy/OpenCV, cheap to import in a simulator worker: no LeRobot and no torch (tactile.wrench's
# network aside; tests/test_imports.py checks that importing the rest of tactile/ does not load it).
LIGHT = ("sim", "tactile", "protocol", "hub", "kinematics", "constants", "errors", "recording", "windows")
# Subpackages that are units of their own, on a layer above the rest of their package: the layer gate wraps
# another policy and the detector, which reads the classifier.
OWN_UNITS = ("policies.layer_gate",)
# Modules of cli/ that are no command: what every command shares.
CLI_SHARED = {"command", "options", "main", "allocator"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, relative imports resolved (``from . import x`` counts as ``pkg.x``)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            found.add(module)
            found |= {f"{module}.{alias.name}" for alias in node.names}  # `from pkg import module`
    return found


def _local(module: str) -> str | None:
    """``module`` without the package's name (the shim as it is), or None for another distribution's."""
    if module == SHIM or module.startswith(f"{PACKAGE}."):
        return module.removeprefix(f"{PACKAGE}.")
    return None


def _inside(module: str | None, prefix: str) -> bool:
    return module is not None and (module == prefix or module.startswith(prefix + "."))


@functools.cache
def _graph() -> dict[str, set[str]]:
    """Each module of the package (named without the package's name) and of the shim, with every module it
    imports (named in full). The package's ``__init__`` is left out: it imports nothing, which
    tests/test_imports.py checks by importing it."""
    paths = sorted((ROOT / PACKAGE).rglob("*.py")) + [ROOT / f"{SHIM}.py"]
    graph = {_local(_module_name(path)): _imports(path) for path in paths}
    graph.pop(None)
    return graph


def _unit(module: str) -> str:
    return next((unit for unit in OWN_UNITS if _inside(module, unit)), module.split(".")[0])


def _layer_of() -> dict[str, int]:
    return {unit: depth for depth, (_, units) in enumerate(LAYERS) for unit in units}


def _arrows() -> set[tuple[str, str, str]]:
    """(importer, imported, what) for each import of one unit by another; ``what`` names the modules
    (for ``from pkg import name``, ``pkg.name`` may be a name of ``pkg`` rather than a module)."""
    return {
        (_unit(module), _unit(_local(target)), f"{module} -> {target}")
        for module, imported in _graph().items()
        for target in imported
        if _local(target) and _unit(module) != _unit(_local(target))
    }


def test_every_unit_of_the_package_has_its_layer():
    units = {_unit(module) for module in _graph()}
    assert units - _layer_of().keys() == set(), "place it in LAYERS and in docs/architecture.md"


def test_no_import_runs_up_or_across_a_layer():
    layer = _layer_of()
    wrong = sorted(
        f"{what} ({LAYERS[layer[a]][0]} importing {LAYERS[layer[b]][0]})"
        for a, b, what in _arrows()
        if layer[b] <= layer[a]
    )
    assert wrong == []


def test_torch_is_imported_only_on_the_models_side():
    importers = sorted(
        module
        for module, imported in _graph().items()
        if any(_inside(target, "torch") for target in imported)
        and not any(_inside(module, prefix) for prefix in TORCH)
    )
    assert importers == []


def test_the_light_layers_import_neither_torch_nor_lerobot():
    heavy = sorted(
        f"{module} -> {target}"
        for module, imported in _graph().items()
        if any(_inside(module, prefix) for prefix in LIGHT)
        for target in imported
        if _inside(target, "lerobot") or (_inside(target, "torch") and not _inside(module, "tactile.wrench"))
    )
    assert heavy == []


def test_no_command_imports_another():
    """Not even the demo: it runs simulate, prepare, lerobot-train and evaluate as a user types them, each
    its own process."""
    commands = {name.replace("-", "_") for name in COMMANDS}
    modules = {path.stem for path in (ROOT / PACKAGE / "cli").glob("*.py")} - {"__init__"}
    assert modules == commands | CLI_SHARED, "a module of cli/ is a command (cli/main.py) or shared"
    between = {
        (module.split(".")[1], _local(target).split(".")[1])
        for module, imported in _graph().items()
        if _inside(module, "cli")
        for target in imported
        if _inside(_local(target), "cli") and _local(target).split(".")[1] in commands
    }
    assert {(a, b) for a, b in between if a != b} == set()
