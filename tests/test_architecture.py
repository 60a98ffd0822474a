"""The package's import graph: no cycles, and imports only run down the data's path.

The layers are written down here once, lowest first. A module may import modules of its own layer
or of a lower one, never of a higher one, and no set of modules may import each other in a cycle.
Lazy imports inside functions count the same as top-level ones.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Source folders and the package names they install as (pyproject's package-dir).
SOURCE_DIRS = {
    "lerobot_egoavflow": ROOT / "lerobot_egoavflow",
    "lerobot_egoavflow.conversion": ROOT / "conversion",
    "lerobot_egoavflow.policies": ROOT / "policies",
    "lerobot_egoavflow.configs": ROOT / "configs",
}

# Lowest first. raw recordings -> conversion -> dataset -> policy -> planning -> env/robot -> experiments;
# planning sits below the policy in the import graph because it is the library the policy calls (the
# sampler takes a denoiser callable and knows nothing of the networks).
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    (
        "foundation",
        (
            "lerobot_egoavflow.geometry",
            "lerobot_egoavflow.errors",
            "lerobot_egoavflow.configs",
            "lerobot_egoavflow.lerobot_compat",
        ),
    ),
    ("data contract", ("lerobot_egoavflow.features", "lerobot_egoavflow.board", "lerobot_egoavflow.flow3d")),
    ("robot models", ("lerobot_egoavflow.robots",)),
    ("conversion", ("lerobot_egoavflow.conversion",)),
    ("perception and planning", ("lerobot_egoavflow.perception", "lerobot_egoavflow.planning")),
    ("policy", ("lerobot_egoavflow.policies",)),
    (
        "environment and robot",
        (
            "lerobot_egoavflow.sim",
            "lerobot_egoavflow.envs",
            "lerobot_egoavflow.hardware",
            "lerobot_egoavflow.deploy",
        ),
    ),
    ("experiments", ("lerobot_egoavflow.experiments",)),
    ("registration", ("lerobot_egoavflow.plugin", "lerobot_policy_egoavflow", "lerobot_egoavflow")),
]


def layer_of(module: str) -> int:
    """Index of the layer of ``module`` (longest matching prefix); unknown modules fail the test."""
    best, best_len = None, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    if best is None:
        raise AssertionError(f"module {module} is in no layer: add it to LAYERS in {Path(__file__).name}")
    return best


def project_modules() -> dict[str, Path]:
    """Every module of the installed package, by its import name."""
    modules = {"lerobot_policy_egoavflow": ROOT / "lerobot_policy_egoavflow.py"}
    for package, folder in SOURCE_DIRS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if any(p.startswith(".") or p == "__pycache__" for p in rel.parts):
                continue
            modules[".".join([package, *parts])] = path
    return modules


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``module`` imports (absolute and relative, top level and inside functions)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()

    def add(name: str) -> None:
        # ``from a.b import c`` may import the module a.b.c or the name c of a.b.
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name and name != module:
            found.add(name)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:
                add(f"{target}.{alias.name}")
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = project_modules()
    known = set(modules)
    return {m: imports_of(m, p, known) for m, p in modules.items()}


def test_every_module_has_a_layer(graph):
    for module in graph:
        layer_of(module)


def test_imports_only_run_down_the_layers(graph):
    upward = []
    for module, targets in graph.items():
        for target in targets:
            if target.startswith(module + ".") or module == "lerobot_egoavflow":
                continue  # a package's __init__ may re-export its own modules
            if layer_of(target) > layer_of(module):
                low, high = LAYERS[layer_of(module)][0], LAYERS[layer_of(target)][0]
                upward.append(f"{module} ({low}) imports {target} ({high})")
    assert not upward, "imports from a higher layer:\n" + "\n".join(sorted(upward))


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module (the import cycles)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def _without_package_reexports(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """A package's ``__init__`` importing its own submodules is not a cycle of concepts."""
    return {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}


def test_no_import_cycles(graph):
    cycles = strongly_connected(_without_package_reexports(graph))
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_the_checker_finds_a_cycle_and_an_upward_import():
    """The checks above can fail: a known cycle and a known upward import are found."""
    assert strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert layer_of("lerobot_egoavflow.experiments.benchmark") > layer_of(
        "lerobot_egoavflow.planning.svdd_sampler"
    )
    assert layer_of("lerobot_egoavflow.conversion.convert") < layer_of("lerobot_egoavflow.policies.egoavflow")
