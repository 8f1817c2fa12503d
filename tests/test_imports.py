"""The import graph of `bronchopt` (read with `ast` from the source, function-level imports included):
no cycle, inference (`register`) never imports training (`train`), and no training task imports another."""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx

PACKAGE = Path(__file__).resolve().parents[1] / "bronchopt"
# train modules every task may import: the loop, shared data, the CLI flags, augmentations
TRAIN_SHARED = {"bronchopt.train", "bronchopt.train.loop", "bronchopt.train.data", "bronchopt.train.cli",
                "bronchopt.train.augment"}
# `train all` runs every task, by design
TRAIN_ORCHESTRATORS = {"bronchopt.train.all"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> nx.DiGraph:
    """bronchopt module -> the bronchopt modules it imports (`from a.b import c` counts as `a.b.c` when
    that is a module, else `a.b`)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    g = nx.DiGraph()
    g.add_nodes_from(modules)
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for t in targets:
                while t and t not in modules:  # `import bronchopt.x.y` names its package chain
                    t = t.rpartition(".")[0]
                if t.startswith("bronchopt") and t != name:
                    g.add_edge(name, t)
    return g


def test_the_graph_is_read_from_the_source():
    g = import_graph()
    assert ("bronchopt.register.refiner", "bronchopt.losses.render") in g.edges
    assert ("bronchopt.train.pose", "bronchopt.train.loop") in g.edges
    assert len(g) > 60


def test_no_import_cycle():
    cycles = list(nx.simple_cycles(import_graph()))
    assert not cycles, f"import cycles: {cycles[:5]}"


def test_register_never_imports_train():
    bad = [(a, b) for a, b in import_graph().edges
           if a.startswith("bronchopt.register") and b.startswith("bronchopt.train")]
    assert not bad, bad


def test_no_training_task_imports_another():
    g = import_graph()
    tasks = {n for n in g if n.startswith("bronchopt.train.") and n not in TRAIN_SHARED | TRAIN_ORCHESTRATORS}
    assert {"bronchopt.train.depth", "bronchopt.train.pose", "bronchopt.train.encoder"} <= tasks
    bad = [(a, b) for a, b in g.edges if a in tasks and b in tasks]
    assert not bad, bad
    # the shared train modules import no task either
    assert not [(a, b) for a, b in g.edges if a in TRAIN_SHARED and b in tasks]
