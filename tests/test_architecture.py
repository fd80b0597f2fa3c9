"""The shape of the package: its import graph, read from the source (AST), has no circles and only
arrows that point down the layers; cameras know no dataset.

Every `import` counts, wherever it stands (module level, inside a function, under
`TYPE_CHECKING`): a lazy import is still a dependency, only a later one.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mf360"

# Lowest first. A module may import modules of its own layer or of a layer below it. A layer is
# the first name below `mf360` (`mf360.cameras.crop` is in "cameras"; "__init__" is mf360 itself).
LAYERS = (
    "__init__",
    "_malloc",
    "_io",
    "_files",
    "_lock",
    "_png_filters",
    "_png",
    "_imageio",
    "channels",
    "projection",
    "cameras",
    "fisheye",
    "datasets",
    "labels",
    "synthetic",
    "shards",
    "model",
    "train",
    "viz",
    "finetune",
    "api",
    "cli",
    "__main__",
)


def module_files(package: Path) -> dict[str, tuple[Path, bool]]:
    """{dotted module name: (file, is a package `__init__`)} of every `.py` below `package`."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return out


def import_graph(package: Path) -> dict[str, set[str]]:
    """{module: the modules of the package it imports}; `from a import b` is an arrow to `a.b`
    when that is a module, else to `a`."""
    modules = module_files(package)
    graph: dict[str, set[str]] = defaultdict(set)
    for name, (path, is_package) in modules.items():
        here = name if is_package else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = here.split(".")[: len(here.split(".")) - node.level + 1]
                    base = ".".join([*parent, *([node.module] if node.module else [])])
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                    for a in node.names
                ]
            graph[name].update(t for t in targets if t in modules and t != name)
        graph.setdefault(name, set())
    return dict(graph)


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def back_arrows(graph: dict[str, set[str]], layers: tuple[str, ...]) -> list[str]:
    """`a -> b` for every import of a higher layer (and of a layer not in `layers`)."""
    rank = {name: i for i, name in enumerate(layers)}
    out = []
    for a, targets in sorted(graph.items()):
        for b in sorted(targets):
            ra, rb = rank.get(layer(a)), rank.get(layer(b))
            if ra is None or rb is None or rb > ra:
                out.append(f"{a} -> {b}")
    return out


def test_the_graph_reader_finds_a_planted_circle_and_back_arrow(tmp_path: Path) -> None:
    """The checks below can fail: a toy package with one circle and one upward import."""
    pkg = tmp_path / "mf360"
    (pkg / "low").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "low" / "__init__.py").write_text("")
    (pkg / "low" / "a.py").write_text("def f():\n    from mf360.low import b\n")
    (pkg / "low" / "b.py").write_text("from . import a\nfrom mf360.high import c\n")
    (pkg / "high.py").write_text("c = 1\nimport mf360.low.a\n")
    graph = import_graph(pkg)
    assert graph["mf360.low.a"] == {"mf360.low.b"}
    assert graph["mf360.low.b"] == {"mf360.low.a", "mf360.high"}
    assert cycles(graph) == [["mf360.high", "mf360.low.a", "mf360.low.b"]]
    assert back_arrows(graph, ("__init__", "low", "high")) == ["mf360.low.b -> mf360.high"]


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph(PACKAGE)


def test_the_import_graph_has_no_circles(graph: dict[str, set[str]]) -> None:
    assert cycles(graph) == []


def test_every_import_points_down_the_layers(graph: dict[str, set[str]]) -> None:
    unknown = sorted({layer(m) for m in graph} - set(LAYERS))
    assert unknown == [], f"add these to LAYERS in their place: {unknown}"
    assert back_arrows(graph, LAYERS) == []


@pytest.mark.parametrize("package", ["mf360.cameras", "mf360.fisheye"])
def test_cameras_know_no_dataset(graph: dict[str, set[str]], package: str) -> None:
    """Not even through another module: nothing `mf360.cameras` / `.fisheye` reaches is a dataset's."""
    start = [m for m in graph if m == package or m.startswith(package + ".")]
    assert start
    seen, todo = set(start), list(start)
    while todo:
        for w in graph[todo.pop()]:
            if w not in seen:
                seen.add(w)
                todo.append(w)
    assert sorted(m for m in seen if m.startswith("mf360.datasets")) == []
    assert {layer(m) for m in seen} <= {"__init__", "_io", "cameras", "fisheye", "channels"}


# demo.py is being changed on another branch (issue 20); it is thinned after that lands.
CLI_OVER_LIMIT = {"demo.py"}


def test_no_cli_file_is_over_200_lines() -> None:
    """`cli/` only parses options and calls one library function per command."""
    lengths = {
        path.name: len(path.read_text(encoding="utf-8").splitlines())
        for path in sorted((PACKAGE / "cli").glob("*.py"))
    }
    assert {name for name, n in lengths.items() if n > 200} == CLI_OVER_LIMIT, lengths


# Folders of tests/ that are not a package folder: shared test code, fixtures' files, tools/.
TEST_SUPPORT = {"helpers", "data", "tools", "__pycache__"}


def test_the_test_folders_mirror_the_package() -> None:
    """tests/<x>/ holds the tests of mf360/<x>/, so a module's tests are found by its path; only
    whole-package tests sit in tests/ itself, and no test file hides among the helpers."""
    tests = PACKAGE.parent / "tests"
    folders = {p.name for p in tests.iterdir() if p.is_dir()} - TEST_SUPPORT
    packages = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    assert folders <= packages, f"test folders without a package folder: {folders - packages}"
    assert not list((tests / "helpers").rglob("test_*.py"))
    for folder in folders:
        assert list((tests / folder).glob("test_*.py")), f"tests/{folder}/ holds no tests"
    # The whole-package tests (import graph, registries, untrusted input, API ...) stay few.
    assert len(list(tests.glob("test_*.py"))) <= 10
