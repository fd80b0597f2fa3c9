"""The shape of a checkout's package: modules, lines, import circles, back-arrows, long CLI files.

    python tools/import_graph.py [REPO]    # REPO defaults to this checkout

Reads the source only (the AST, as tests/test_architecture.py does, whose graph and layer order
it uses). Top-level folders unknown to the layer order (the dataset packages of older layouts:
kitti360/, semantickitti/, sources/, detect.py) are placed where datasets/ is.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_architecture as arch


def main(repo: Path) -> None:
    package = repo / "mf360"
    graph = arch.import_graph(package)
    layers = list(arch.LAYERS)
    for extra in sorted({arch.layer(m) for m in graph} - set(layers)):
        layers.insert(layers.index("datasets"), extra)
    circles = arch.cycles(graph)
    back = arch.back_arrows(graph, tuple(layers))
    lines = sum(len(p.read_text(encoding="utf-8").splitlines()) for p in package.rglob("*.py"))
    print(f"{len(graph)} modules, {lines} lines")
    print(f"{len(circles)} import circles: {circles}")
    print(f"{len(back)} back-arrows" + "".join(f"\n  {b}" for b in back))
    long = {
        p.name: n
        for p in sorted((package / "cli").glob("*.py"))
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > 200
    }
    print(f"cli files over 200 lines: {long}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1])
