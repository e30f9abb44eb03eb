"""The code's layout rules: small modules, no private imports across modules, no import cycle,
no capability probes with ``hasattr``, and the operator protocol kept by every operator."""

import ast
import sys
from pathlib import Path

import numpy as np
import pytest

import bayesart

ROOT = Path(bayesart.__file__).parent
MAX_LINES = 500


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = ["bayesart", *p.relative_to(ROOT).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _runtime_imports(tree: ast.AST):
    """Import nodes, leaving out ``if TYPE_CHECKING:`` blocks (annotations only)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) \
                and node.test.id == "TYPE_CHECKING":
            skip.update(id(n) for b in node.body for n in ast.walk(b))
    return [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)
            and id(n) not in skip]


def _graph():
    mods = _modules()
    graph = {m: set() for m in mods}
    private = []
    for m, path in mods.items():
        package = m if path.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in _runtime_imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                graph[m] |= {a.name for a in node.names if a.name in mods} - {m}
                continue
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if not name.startswith("bayesart"):
                continue
            for a in node.names:
                target = f"{name}.{a.name}" if f"{name}.{a.name}" in mods else name
                if target in mods and target != m:
                    graph[m].add(target)
                if a.name.startswith("_") and not a.name.endswith("__"):  # dunders are public
                    private.append(f"{m} imports {name}.{a.name}")
    return graph, private


def test_no_module_is_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in ROOT.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, long


def test_no_private_name_is_imported_across_modules():
    _, private = _graph()
    assert not private, private


def test_the_import_graph_has_no_cycle():
    graph, _ = _graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(v, path):
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(w):] + [w]))
            if w not in state:
                visit(w, path + [w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])


def test_no_hasattr_probe_in_the_package():
    """Capabilities are protocols (``isinstance``), not attribute probes."""
    probes = [f"{p.relative_to(ROOT)}:{n.lineno}" for p in ROOT.rglob("*.py")
              for n in ast.walk(ast.parse(p.read_text()))
              if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
              and n.func.id == "hasattr"]
    assert not probes, probes


def test_every_file_the_package_writes_goes_through_an_atomic_write():
    """No ``Path.write_text`` / ``write_bytes``: a killed run must not leave half a file."""
    plain = [f"{p.relative_to(ROOT)}:{n.lineno}" for p in ROOT.rglob("*.py")
             for n in ast.walk(ast.parse(p.read_text()))
             if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
             and n.func.attr in ("write_text", "write_bytes")]
    assert not plain, plain


OPERATOR_NAMES = {"operator", "op", "rom", "forward", "source", "fom"}


def test_every_operator_argument_is_annotated():
    """A parameter that holds a forward operator says which protocol or class it is."""
    bare = []
    for m, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                a = node.args
                for arg in a.posonlyargs + a.args + a.kwonlyargs:
                    if arg.arg in OPERATOR_NAMES and arg.annotation is None:
                        bare.append(f"{m}.{node.name}({arg.arg})")
    assert not bare, bare


def test_the_cycle_check_finds_a_cycle(tmp_path, monkeypatch):
    """The check above can fail: two modules importing each other are found."""
    pkg = tmp_path / "bayesart"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import x\n")
    (pkg / "b.py").write_text("from .a import y\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", pkg)
    with pytest.raises(AssertionError, match="import cycle"):
        test_the_import_graph_has_no_cycle()


def test_the_linear_operator_keeps_the_protocol():
    from bayesart.operators.protocol import ForwardOperator, HasBox, HasJacobian, Projecting
    from bayesart.verification.linear import LinearOperator

    op = LinearOperator(np.ones((2, 3, 1, 2)), np.ones((1, 3, 1, 2)),
                        box={"G_s": (1.0, 2.0), "alpha": (0.5, 1.0)})
    for proto in (ForwardOperator, HasJacobian, HasBox, Projecting):
        assert isinstance(op, proto), proto.__name__
