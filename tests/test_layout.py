"""drive's modules import upstream only, in data-flow order (../shared/STYLE.md), lazy imports included."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "drive"
# Lower layers first; a module may import only from layers strictly below its own.
LAYERS = [
    {"runs", "seeding", "stats", "sim"},
    {"envs"},
    {"experts", "frames"},
    {"rollout"},
    {"policies"},
    {"dataset", "metrics"},
    {"collect", "bc", "report"},
    {"evaluate"},
    {"dagger", "finetune"},
    {"pipeline"},
    {"cli"},
    {"__main__"},
]
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}


def _module_of(path: Path) -> str:
    relative = path.relative_to(PACKAGE)
    return relative.parts[0].removesuffix(".py")


def _drive_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("drive."):
            found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("drive.")}
    return found


def test_every_module_has_a_layer():
    modules = {_module_of(p) for p in PACKAGE.rglob("*.py")} - {"__init__"}
    assert modules <= set(LAYER), sorted(modules - set(LAYER))


def test_imports_point_upstream_only():
    wrong = []
    for path in PACKAGE.rglob("*.py"):
        module = _module_of(path)
        if module == "__init__":
            continue
        for imported in _drive_imports(path) - {module}:
            if LAYER[imported] >= LAYER[module]:
                wrong.append(f"{path.relative_to(PACKAGE)} imports drive.{imported}")
    assert not wrong, wrong
