"""The package's structure: imports go one way (layers), no cycle, no import hidden in a
function, no module over 600 lines.  Read from the source with ``ast`` (nothing is imported)."""

from __future__ import annotations

import ast
import pathlib

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "zebrajax"

# Lower layers never import higher ones; two packages of one layer never import each other.
LAYERS = {
    "storage": -1,  # atomic writes, folder locks, full-disk errors: every writer's
    "config": 0, "surface": 0, "formats": 0,
    "rendering": 1,
    "data": 2,
    "model": 3,
    "training": 4, "pose": 4,
    "evaluation": 5,
    # entry points and the public facade
    "train": 6, "evaluate": 6, "sweep": 6, "encode": 6, "synthesize": 6, "render_labels": 6,
    "convert": 6, "predict": 6,
}
INFERENCE = ("zebrajax.pose", "zebrajax.predict")
NOT_FOR_INFERENCE = ("zebrajax.training", "zebrajax.evaluation", "zebrajax.sweep",
                     "zebrajax.train", "zebrajax.evaluate")


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The module that an imported dotted name refers to (a module, or a name inside one)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(path: pathlib.Path) -> list[tuple[str, bool]]:
    """(imported zebrajax module, at module level?) of a file."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    for n in tree.body:  # imports under a module-level `if`/`try` count as module level
        if isinstance(n, (ast.If, ast.Try)):
            top |= {id(c) for c in ast.walk(n)}
    out = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names]
        for n in names:
            if n.split(".")[0] == "zebrajax":
                target = _resolve(n)
                if target and target != "zebrajax":
                    out.append((target, id(node) in top))
    return out


GRAPH = {m: sorted({t for t, _ in _imports(p)}) for m, p in MODULES.items()}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1]) if len(parts) > 1 else None


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if m != "zebrajax" and _layer(m) is None]
    assert not missing, f"add these to LAYERS: {missing}"


def test_no_import_inside_a_function():
    hidden = [(m, t) for m, p in MODULES.items() for t, top in _imports(p) if not top]
    assert not hidden, f"zebrajax imports inside functions: {hidden}"


def test_imports_go_down_the_layers():
    wrong = []
    for m, targets in GRAPH.items():
        for t in targets:
            same_package = m.split(".")[:2] == t.split(".")[:2]
            if m != "zebrajax" and not same_package and _layer(t) >= _layer(m):
                wrong.append(f"{m} (layer {_layer(m)}) imports {t} (layer {_layer(t)})")
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle():
    state, cycles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for t in GRAPH.get(m, []):
            if state.get(t) == "open":
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack + [t])
        state[m] = "done"

    for m in GRAPH:
        if m not in state:
            visit(m, [m])
    assert not cycles, f"import cycles: {cycles}"


def _closure(start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += GRAPH.get(m, [])
    return seen


@pytest.mark.parametrize("module", [m for m in MODULES if m.startswith(INFERENCE)])
def test_inference_imports_no_training_or_evaluation(module):
    bad = sorted(m for m in _closure(module) if m.startswith(NOT_FOR_INFERENCE))
    assert not bad, f"{module} reaches {bad}"


@pytest.mark.parametrize("module", [m for m in MODULES if m.startswith("zebrajax.training")])
def test_training_imports_no_inference_or_evaluation(module):
    bad = sorted(m for m in _closure(module)
                 if m.startswith(("zebrajax.pose", "zebrajax.predict", "zebrajax.evaluation")))
    assert not bad, f"{module} reaches {bad}"


def test_no_module_over_600_lines():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > 600}
    assert not long, long


def test_the_checker_sees_a_hidden_import(tmp_path):
    """The import reader finds an import inside a function (so the tests above can fail)."""
    f = tmp_path / "x.py"
    f.write_text("import os\n\ndef g():\n    from zebrajax.pose import pnp\n    return pnp\n")
    assert _imports(f) == [("zebrajax.pose.pnp", False)]
