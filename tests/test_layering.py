"""The package's layering: every import (at module level or inside a function) goes to its own layer or one
below, no module imports itself back through others, and the models build without the simulator."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: bottom to top: a module may import from its own layer and the layers below (the keys, the arm's numbers and
#: the weight files' whereabouts at the bottom; the installation report below the CLI that prints it)
LAYERS = [
    ("actaim2", "actaim2.keys", "actaim2.robot", "actaim2.weights"),
    ("actaim2.envs",),
    ("actaim2.modules",),
    ("actaim2.collectors",),
    ("actaim2.objectives",),
    ("actaim2.trainers",),
    ("actaim2.evaluation",),
    ("actaim2.pipeline",),
    ("actaim2.doctor",),
    ("actaim2.cli",),
]
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted((ROOT / "actaim2").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _imports(module: str, path: Path):
    """``(line, imported actaim2 module)`` for every import statement of ``module``, relative or absolute."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1] + [node.module or ""]).strip(".") \
                if node.level else node.module
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != module:
                yield node.lineno, target


GRAPH = {m: sorted(set(_imports(m, p))) for m, p in MODULES.items()}


def _layer(module: str) -> int:
    return LAYER[".".join(module.split(".")[:2])]


def test_every_module_has_a_layer():
    assert not [m for m in MODULES if ".".join(m.split(".")[:2]) not in LAYER], "place them in LAYERS"


def test_imports_go_only_downward():
    upward = [f"{MODULES[m].relative_to(ROOT)}:{line}: {m} imports {t}" for m, edges in GRAPH.items()
              for line, t in edges if _layer(t) > _layer(m)]
    assert not upward, "\n".join(upward)


def test_no_import_cycles():
    deps = {m: {t for _, t in edges} for m, edges in GRAPH.items()}
    cycles, state = [], {}  # state: 1 on the current path, 2 done

    def visit(m, path):
        state[m] = 1
        for t in sorted(deps[m]):
            if state.get(t) == 1:
                cycles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[m] = 2

    for m in sorted(deps):
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_the_models_losses_and_trainers_import_without_the_simulator_and_the_task_registers_on_use():
    code = ("import sys, gymnasium, actaim2.modules, actaim2.objectives, actaim2.trainers, actaim2.envs\n"
            "sim = sorted(m for m in sys.modules if m.split('.')[0] in ('sapien', 'mani_skill'))\n"
            "assert not sim, sim[:5]\n"
            "assert 'KeyPoseEnv' in dir(actaim2.envs) and 'KeyPoseEnv' in actaim2.envs.__all__\n"
            "from actaim2.envs import ENV_ID\n"
            "assert 'sapien' in sys.modules and ENV_ID in gymnasium.registry\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
