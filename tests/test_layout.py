"""drive's modules import upstream only, in data-flow order (../shared/STYLE.md), lazy imports included."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "drive"
# Lower layers first; a module may import only from layers strictly below its own.
LAYERS = [
    {"numerics", "runs", "seeding", "stats", "sim"},
    {"envs"},
    {"experts"},
    {"rollout"},
    {"policies"},
    {"dataset", "metrics"},
    {"demo_replay", "rewards"},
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


# Where highway-env may be imported and its simulator read: the scenarios, the simulation layer (the cores
# and the frame source), and the experts that read the simulator by design (privileged, or building the
# kinematics observation from it for image scenarios).
SIMULATOR_DOOR = {"envs.py", "sim", "experts/vi.py", "experts/view.py", "experts/planner.py"}


def _inside_door(path: Path) -> bool:
    relative = path.relative_to(PACKAGE).as_posix()
    return any(relative == door or relative.startswith(door + "/") for door in SIMULATOR_DOOR)


def _imports_highway_env(tree: ast.AST) -> bool:
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "highway_env":
            return True
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] == "highway_env" for a in node.names):
            return True
    return False


def _reads_the_simulator(tree: ast.AST) -> bool:
    """`env.unwrapped` (the highway-env object) or a road or vehicle attribute of it."""
    return any(
        isinstance(node, ast.Attribute) and node.attr in ("unwrapped", "road", "vehicle")
        for node in ast.walk(tree)
    )


def test_highway_env_is_read_only_behind_its_door():
    wrong = []
    for path in PACKAGE.rglob("*.py"):
        if _inside_door(path):
            continue
        tree = ast.parse(path.read_text())
        if _imports_highway_env(tree) or _reads_the_simulator(tree):
            wrong.append(str(path.relative_to(PACKAGE)))
    assert not wrong, wrong


def test_the_door_check_sees_a_simulator_read():
    assert _reads_the_simulator(ast.parse("speed = env.unwrapped.vehicle.speed"))
    assert _imports_highway_env(ast.parse("from highway_env.road.road import Road"))
    assert not _reads_the_simulator(ast.parse("speed = episode.ego['speed_mps']"))


def test_one_table_says_what_each_algorithm_is():
    from typing import get_args

    from drive.policies import ALGORITHMS, Algorithm

    assert set(get_args(Algorithm)) == set(ALGORITHMS)
    strings = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            # An algorithm's name compared with == or `in` outside the table is a choice spelled out again.
            if isinstance(node, ast.Compare) and any(
                isinstance(c, ast.Constant) and c.value in ALGORITHMS for c in [node.left, *node.comparators]
            ):
                strings.append(f"{path.relative_to(PACKAGE)}:{node.lineno}")
    assert not strings, strings
