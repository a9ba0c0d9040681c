"""The shape of the code, read from its import graph (stdlib ``ast``, nothing imported).

Every ``import`` and ``from ... import`` in shared, sim, administrator, pyrobot and deploy, at
module level and inside functions, relative imports resolved, ``from pkg import module``
resolved to the module. The rules:

(a) no import cycle, function-level imports included (a cycle hidden behind a lazy import is
    still two modules that cannot be understood one without the other);
(b) layers: shared imports only shared; sim, administrator and pyrobot import shared and
    themselves, never each other; deploy may import anything;
(c) no private name (``_x``) imported from another module: what two modules share is public in
    the module both import;
(d) function-level imports only in the CLI modules (``commands.py``, ``deploy/cli.py``: their
    handlers keep ``flock --help`` fast) or of an optional heavy third-party package
    (:data:`HEAVY_OPTIONAL`).

Each rule is checked per top-level package, and checked once on a small tree made to break it
(so none of them passes by reading nothing).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "sim", "administrator", "pyrobot", "deploy")

# who may import whom (top-level packages); deploy: anything
LAYERS = {
    "shared": {"shared"},
    "sim": {"shared", "sim"},
    "administrator": {"shared", "administrator"},
    "pyrobot": {"shared", "pyrobot"},
}

# third-party packages a function may import: optional extras, or too heavy to load at import
# time for code paths that rarely need them
HEAVY_OPTIONAL = {
    "matplotlib": "figures only; slow to import",
    "cv2": "OpenCV: slow to import; the simulated camera and vision import light (test_camera_render.py)",
    "numba": "optional compiled kernels; slow to import",
    "gxipy": "Daheng camera SDK: optional, vendor-installed",
    "harvesters": "GenICam cameras: optional extra",
    "dask": "sweeps on a cluster: optional extra",
    "distributed": "sweeps on a cluster: optional extra",
    "playwright": "the live view's browser test driver: optional",
    "hypothesis": "flock fuzz: a test-time dependency",
    "dbus_fast": "BlueZ over D-Bus: Linux hosts only",
}


@dataclass(frozen=True)
class Import:
    """One import statement's edge: ``importer`` (module name) -> ``target`` (the module
    imported, first-party resolved to a module of the tree, else the dotted name as written),
    ``names`` taken from it, at ``line``, ``lazy`` when inside a function."""

    importer: str
    target: str
    names: tuple[str, ...]
    line: int
    lazy: bool
    path: str


def modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """Module name -> file, for every ``.py`` under the packages (``pkg/__init__.py`` is ``pkg``)."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _resolve(name: str, known: dict[str, Path]) -> str:
    """The longest prefix of dotted ``name`` that is a module of the tree, or ``name``."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in known:
            return ".".join(parts[:k])
    return name


class _Visitor(ast.NodeVisitor):
    def __init__(self, module: str, is_package: bool, known: dict[str, Path], path: str):
        self.module, self.known, self.path = module, known, path
        self.package = module if is_package else module.rpartition(".")[0]
        self.depth = 0
        self.found: list[Import] = []

    def _function(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            self.found.append(
                Import(self.module, _resolve(alias.name, self.known), (), node.lineno, self.depth > 0, self.path)
            )

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            base = self.package.split(".")
            if node.level > 1:
                base = base[: len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if source == "__future__":
            return
        plain = []
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            if sub in self.known:  # from pkg import module: an edge to that module
                self.found.append(Import(self.module, sub, (), node.lineno, self.depth > 0, self.path))
            else:
                plain.append(alias.name)
        if plain or not node.names:
            self.found.append(
                Import(self.module, _resolve(source, self.known), tuple(plain), node.lineno, self.depth > 0, self.path)
            )


def imports(root: Path = ROOT, packages=PACKAGES) -> list[Import]:
    """Every import in the tree (see the module docstring)."""
    known = modules(root, packages)
    out: list[Import] = []
    for name, path in known.items():
        v = _Visitor(name, path.name == "__init__.py", known, str(path.relative_to(root)))
        v.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        out.extend(v.found)
    return out


def _top(name: str) -> str:
    return name.split(".", 1)[0]


def cycles(found: list[Import], packages=PACKAGES) -> list[list[str]]:
    """The strongly connected components of more than one module of the first-party graph
    (Tarjan, iterative), each sorted."""
    graph: dict[str, set[str]] = {}
    for imp in found:
        graph.setdefault(imp.importer, set())
        if _top(imp.target) in packages and imp.target != imp.importer:
            graph[imp.importer].add(imp.target)
            graph.setdefault(imp.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return sorted(out)


def _where(imp: Import) -> str:
    return f"{imp.path}:{imp.line}"


def layer_violations(found: list[Import], packages=PACKAGES) -> list[str]:
    return [
        f"{_where(i)}: {i.importer} imports {i.target}"
        for i in found
        if _top(i.importer) in LAYERS and _top(i.target) in packages and _top(i.target) not in LAYERS[_top(i.importer)]
    ]


def private_imports(found: list[Import], packages=PACKAGES) -> list[str]:
    out = []
    for i in found:
        if _top(i.target) not in packages or i.target == i.importer:
            continue
        private = [n for n in i.names if n.startswith("_") and not (n.startswith("__") and n.endswith("__"))]
        private += [p for p in i.target.split(".") if p.startswith("_") and not p.startswith("__")][:1]
        if private:
            out.append(f"{_where(i)}: {i.importer} takes {', '.join(private)} from {i.target}")
    return out


def is_cli_module(name: str) -> bool:
    return name == "deploy.cli" or name.rpartition(".")[2] == "commands"


def function_level_imports(found: list[Import]) -> list[str]:
    return [
        f"{_where(i)}: {i.importer} imports {i.target} inside a function"
        for i in found
        if i.lazy and not is_cli_module(i.importer) and _top(i.target) not in HEAVY_OPTIONAL
    ]


# ---------------------------------------------------------------------------------------------

FOUND = imports()


def _of(package: str, found: list[Import]) -> list[Import]:
    return [i for i in found if _top(i.importer) == package]


def test_the_graph_is_read():
    # a reader that found nothing would pass every rule below
    assert len(modules(ROOT)) > 100
    assert any(i.importer == "deploy.cli" and i.target == "shared.errors" for i in FOUND)
    assert any(i.lazy for i in FOUND)


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle(package):
    found = [c for c in cycles(FOUND) if any(_top(m) == package for m in c)]
    assert not found, "import cycles (function-level imports included):\n" + "\n".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("package", PACKAGES)
def test_layer_order(package):
    bad = layer_violations(_of(package, FOUND))
    allowed = "anything" if package not in LAYERS else ", ".join(sorted(LAYERS[package]))
    assert not bad, f"{package} may import {allowed} only:\n" + "\n".join(bad)


@pytest.mark.parametrize("package", PACKAGES)
def test_no_private_name_imported_across_modules(package):
    bad = private_imports(_of(package, FOUND))
    assert not bad, "private names imported from another module (make them public where both import):\n" + "\n".join(
        bad
    )


@pytest.mark.parametrize("package", PACKAGES)
def test_function_level_imports_only_in_cli_handlers(package):
    bad = function_level_imports(_of(package, FOUND))
    assert not bad, (
        "function-level imports outside the CLI modules (commands.py, deploy/cli.py) of other than "
        f"{sorted(HEAVY_OPTIONAL)}: move them to module level:\n" + "\n".join(bad)
    )


def test_every_rule_finds_a_deliberately_bad_tree(tmp_path):
    files = {
        "shared/__init__.py": "",
        "shared/base.py": "import sim.a\n",  # (b): shared imports sim
        "sim/__init__.py": "",
        "sim/a.py": "from . import b\n_secret = 1\n",
        "sim/b.py": "def f():\n    from .a import _secret\n    import numba\n    return _secret\n",  # (a) (c) (d)
        "sim/commands.py": "def handler():\n    import sim.a\n",  # allowed: a CLI handler
        "administrator/__init__.py": "",
        "administrator/x.py": "from sim import a\n",  # (b): administrator imports sim
        "pyrobot/__init__.py": "",
        "deploy/__init__.py": "",
        "deploy/run.py": "from sim.a import b\nimport administrator.x\n",  # deploy may import anything
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text, encoding="utf-8")
    found = imports(tmp_path)
    assert cycles(found) == [["sim.a", "sim.b"]]
    assert sorted(v.split(": ", 1)[1] for v in layer_violations(found)) == [
        "administrator.x imports sim.a",
        "shared.base imports sim.a",
    ]
    assert [v.split(": ", 1)[1] for v in private_imports(found)] == ["sim.b takes _secret from sim.a"]
    assert [v.split(": ", 1)[1] for v in function_level_imports(found)] == ["sim.b imports sim.a inside a function"]
    assert "sim/b.py:2" in function_level_imports(found)[0]
