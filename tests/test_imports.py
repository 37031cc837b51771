"""The import graph of ``hpga_fast`` and ``hpga_kernels`` has no cycles.

Every ``import`` / ``from ... import`` of each module under ``hpga_fast/`` and ``kernels/`` (the
``hpga_kernels`` package) is read with :mod:`ast`, at module level and inside functions alike (a
deferred import still ties the two modules together). ``from pkg import name`` points at the
submodule ``pkg.name`` when there is one, else at ``pkg``. A module does not depend on its own
parent package's ``__init__`` merely by living inside it (Python runs that first, but a package
that re-exports its submodules is not a loop).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = {"hpga_fast": ROOT / "hpga_fast", "hpga_kernels": ROOT / "kernels"}


def _modules() -> dict[str, Path]:
    out = {}
    for top, root in TREES.items():
        for f in sorted(root.rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([top, *parts])] = f
    return out


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _target(name: str, modules: dict[str, Path]) -> str | None:
    """The module of ``name`` we know: itself, else its longest known prefix."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        cand = ".".join(parts[:n])
        if cand in modules:
            return cand
    return None


def import_graph() -> dict[str, set[str]]:
    """``{module: modules it imports}`` over ``hpga_fast.*`` and ``hpga_kernels.*``."""
    modules = _modules()
    graph: dict[str, set[str]] = {}
    for mod, path in modules.items():
        package = mod if _is_package(path) else mod.rpartition(".")[0]
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: resolved against this module's package
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                # the submodule when ``name`` is one, else the package itself
                names = [f"{src}.{a.name}" if f"{src}.{a.name}" in modules else src
                         for a in node.names]
            else:
                continue
            for n in names:
                t = _target(n, modules)
                if t is not None and t != mod and not mod.startswith(t + "."):
                    deps.add(t)
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_graph_reader_sees_imports_of_every_form():
    graph = import_graph()
    # module level, absolute: the trainer uses the captured step and the run directory rules
    assert "hpga_fast.train.captured" in graph["hpga_fast.train.trainer"]
    assert "hpga_fast.train.rundir" in graph["hpga_fast.train.run"]
    # ``from pkg import submodule`` points at the submodule, not the package
    assert "hpga_fast.train.distributed" in graph["hpga_fast.train.cli"]
    assert "hpga_fast.train" not in graph["hpga_fast.train.cli"]
    # inside a function: the export CLI imports export_checkpoint when it runs
    assert "hpga_fast.train" in graph["hpga_fast.export"]
    # the kernels package, read from kernels/ under its import name
    assert any(m.startswith("hpga_kernels.") for m in graph["hpga_kernels"])


def test_cycle_finder_finds_a_loop():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    found = cycles(import_graph())
    assert found == [], f"import cycles: {found}"


# The README's layering, lowest first; the CLIs and their packages sit on top of all of it.
LAYERS = ("hpga_fast.pga", "hpga_kernels", "hpga_fast.ops", "hpga_fast.nn", "hpga_fast.policy")
TOP = ("hpga_fast.train", "hpga_fast.eval", "hpga_fast.export", "hpga_fast.experiment",
       "hpga_fast.profile")


def _layer(mod: str) -> int | None:
    for i, prefix in enumerate(LAYERS + TOP):
        if mod == prefix or mod.startswith(prefix + "."):
            return min(i, len(LAYERS))
    return None


def test_imports_point_down():
    up = [
        (m, d)
        for m, deps in sorted(import_graph().items())
        if (lm := _layer(m)) is not None and lm < len(LAYERS)
        for d in sorted(deps)
        if (ld := _layer(d)) is not None and ld > lm
    ]
    assert up == [], f"imports pointing up the layers {LAYERS} -> CLIs: {up}"
    assert _layer("hpga_fast.train.trainer") == len(LAYERS) > _layer("hpga_fast.policy.ema")
