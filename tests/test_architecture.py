"""The import contract (docs/architecture.md): data flows down the pipeline stages.

Read from the source tree's syntax (no imports executed), every ``import`` of a topopt_gran
module, at the top of a module or inside a function, is an edge. The contract:

1. a module imports only its own stage or an earlier one in :data:`STAGES`;
2. the forbidden edges of :data:`FORBIDDEN` are absent (the optimisers see no physics, the
   assembly no concrete element, an element no solver);
3. the module graph has no cycle, function-local imports included -- so no local import can
   exist only to dodge one. Imports under ``if TYPE_CHECKING:`` are for type checkers only and
   never run; they are not edges.

The test of the contract itself adds an upward import to a copy of the tree and checks that it
is caught.
"""
from __future__ import annotations

import ast
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: The stages, first to last. A module in a stage may import modules of its own stage and of
#: earlier ones. ``elements`` and ``problems`` are plugins: they see the model (and problems
#: the design, responses and analysis a problem declares), never the solvers' internals.
STAGES = ["errors", "checks", "measures", "model", "elements", "design", "solve", "responses", "analysis",
          "adjoint", "reduced", "problems", "io", "optim", "batch", "studies", "cli"]

#: Edges forbidden even where the stage order would allow them: (importer prefix, imported prefix).
FORBIDDEN = [
    ("optim", "model"), ("optim", "design"), ("optim", "solve"), ("optim", "responses"),
    ("optim", "adjoint"), ("optim", "reduced"), ("optim", "elements"), ("optim", "analysis"),
    ("solve.assembly", "elements"), ("elements", "solve"), ("elements", "adjoint"),
    ("elements", "design"), ("solve", "optim"), ("adjoint", "optim"),
]

#: Modules that are not part of a stage: the package root and the 0.1 path aliases.
UNSTAGED = {"", "_moved"}


def source_modules(root: pathlib.Path) -> dict[str, pathlib.Path]:
    """``"solve.simulate" -> path`` for topopt_gran/, elements/ and problems/ (installed under the
    topopt_gran namespace)."""
    out = {}
    for folder, prefix in (("topopt_gran", ""), ("elements", "elements"), ("problems", "problems")):
        base = root / folder
        for path in base.rglob("*.py"):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(([prefix] if prefix else []) + parts)] = path
    return out


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    package = package[:len(package) - node.level + 1]
    return ".".join(["topopt_gran", *[p for p in package if p]] + ([node.module] if node.module else []))


def _is_type_checking(node) -> bool:
    return isinstance(node, ast.If) and (getattr(node.test, "id", None) == "TYPE_CHECKING"
                                         or getattr(node.test, "attr", None) == "TYPE_CHECKING")


def imports_of(module: str, path: pathlib.Path, known: set[str]) -> list[tuple[str, int]]:
    """The topopt_gran modules ``module`` imports, as ``(module, line)``; ``from pkg import name``
    counts as importing ``pkg.name`` when that is a module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    type_only = {id(n) for block in ast.walk(tree) if _is_type_checking(block)
                 for stmt in block.body for n in ast.walk(stmt)}
    found = []
    for node in ast.walk(tree):
        if id(node) in type_only:  # 'if TYPE_CHECKING:' imports never run
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node, module, path.name == "__init__.py")
            rel = base[len("topopt_gran."):]
            # 'from pkg import mod' imports the module pkg.mod; 'from pkg import name', pkg itself
            names = [f"{base}.{a.name}" if f"{rel}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for name in names:
            if name.startswith("topopt_gran.") and name[len("topopt_gran."):] in known:
                found.append((name[len("topopt_gran."):], node.lineno))
    return sorted(set(found))


def stage_of(module: str) -> str:
    return module.split(".")[0]


def violations(root: pathlib.Path) -> list[str]:
    """Every breach of the contract, one line each (empty when the tree keeps it)."""
    modules = source_modules(root)
    known = set(modules)
    graph = {m: imports_of(m, p, known) for m, p in modules.items()}
    out = []
    for m, edges in sorted(graph.items()):
        for target, line in edges:
            if target == m or m in UNSTAGED or target in UNSTAGED:
                continue
            a, b = stage_of(m), stage_of(target)
            where = f"{modules[m].relative_to(root)}:{line}: {m} imports {target}"
            if a in STAGES and b in STAGES and STAGES.index(b) > STAGES.index(a):
                out.append(f"{where} (upward: stage {a!r} is before {b!r})")
            for src, dst in FORBIDDEN:
                if (m == src or m.startswith(src + ".")) and (target == dst or target.startswith(dst + ".")):
                    out.append(f"{where} (forbidden: {src} -> {dst})")
    out += [f"import cycle: {' -> '.join(c)}" for c in cycles({m: [t for t, _ in e] for m, e in graph.items()})]
    return out


def cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w == v:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_tree_keeps_the_import_contract():
    found = violations(ROOT)
    assert not found, "import contract broken:\n" + "\n".join(found)


def test_every_module_is_in_a_stage():
    unknown = sorted({stage_of(m) for m in source_modules(ROOT)} - set(STAGES) - UNSTAGED)
    assert not unknown, f"modules outside every stage: {unknown}; add the stage to STAGES in order"


def _copy_tree(tmp_path):
    for folder in ("topopt_gran", "elements", "problems"):
        shutil.copytree(ROOT / folder, tmp_path / folder, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


@pytest.mark.parametrize("module, line, expect", [
    ("solve/assembly.py", "from topopt_gran.optim import get_optimizer", "upward"),
    ("model/scene.py", "    from topopt_gran.cli.app import main", "upward"),  # a local import counts
    ("optim/base.py", "from topopt_gran.model.scene import Scene", "forbidden: optim -> model"),
    ("solve/assembly.py", "from topopt_gran.elements import hertz_sphere", "forbidden: solve.assembly -> elements"),
    ("model/materials.py", "    from topopt_gran.model.scene import Scene", "import cycle"),  # scene imports materials
])
def test_the_contract_catches_a_bad_import(tmp_path, module, line, expect):
    tree = _copy_tree(tmp_path)
    before = set(violations(tree))
    path = tree / "topopt_gran" / module
    if line.startswith("    "):
        line = "def _added():\n" + line + "\n"
    path.write_text(path.read_text() + "\n" + line + "\n")
    new = set(violations(tree)) - before
    assert any(expect in v for v in new), new


def test_the_0_1_module_paths_still_import_as_the_same_modules():
    """A problem module written against the flat 0.1 paths keeps working: the old path is the
    new module itself (one class, one registry), with a DeprecationWarning naming the new path."""
    import importlib
    import sys

    from topopt_gran import _moved

    for old, new in _moved.MOVED.items():
        sys.modules.pop(f"topopt_gran.{old}", None)
        with pytest.warns(DeprecationWarning, match=f"topopt_gran.{old} has moved to topopt_gran.{new}"):
            mod = importlib.import_module(f"topopt_gran.{old}")
        assert mod is importlib.import_module(f"topopt_gran.{new}")
    from topopt_gran.integrators.base import State
    from topopt_gran.solve.integrators.base import State as NewState
    assert State is NewState  # a module inside a moved package too
    from topopt_gran.reduced import OptimizationSpec, ReducedProblem
    from topopt_gran.reduced.functional import OptimizationSpec as Spec, ReducedProblem as RP
    assert (OptimizationSpec, ReducedProblem) == (Spec, RP)  # an old module that became a package


def test_every_package_is_installed():
    """pyproject.toml lists the packages one by one (elements/ and problems/ are mapped into the
    namespace), so a new folder must be added there or a wheel would leave it out."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "topopt_gran").rglob("__init__.py")}
    assert not folders - listed, f"packages missing from pyproject.toml: {sorted(folders - listed)}"
