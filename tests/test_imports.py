"""The import graph of ``fgslam``: no cycles, no arrow from the back-end, front-end or pipeline up into the
simulator, and reading a TU Delft ``.mat`` without loading gtsam.

The graph is read from the source with :mod:`ast`, not by importing: every ``import`` statement counts, at the
top of a module, under ``if TYPE_CHECKING``, or inside a function (an import hidden in a function is still an
arrow between the two modules). ``from a import b`` is an arrow to ``a.b`` when ``b`` is a submodule, else to
``a``; relative imports are resolved against the importing module's package.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from collections import deque
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "fgslam"

# arrows allowed to close a cycle (none: MethodOutput moved to fgslam/backend/method.py)
PENDING_EDGES: set[tuple[str, str]] = set()

# the parts that must not depend on the simulator (fgslam.online: the pipeline's new home)
NO_SIM_PREFIXES = ("fgslam.backend", "fgslam.frontend", "fgslam.pipeline", "fgslam.online")
# composes every part's settings, the simulator's (SimConfig) too: a path through it is not the part's own arrow
CONFIG_COMPOSER = "fgslam.config"

Graph = dict[str, dict[str, list[str]]]  # module -> imported module -> ["file:line", ...]


def module_names() -> dict[str, Path]:
    """Every module of the package by dotted name (a package by its ``__init__.py``)."""
    out: dict[str, Path] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _owner(name: str, modules: dict[str, Path]) -> str | None:
    """The module ``name`` denotes: itself, else its nearest enclosing module (``a.b.attr`` -> ``a.b``)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> Graph:
    modules = module_names()
    graph: Graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges: dict[str, list[str]] = {}

        def add(target: str | None, line: int, _edges: dict[str, list[str]] = edges, _name: str = name,
                _path: Path = path) -> None:
            if target is not None and target != _name:
                _edges.setdefault(target, []).append(f"{_path.relative_to(REPO)}:{line}")

        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "fgslam":
                        add(_owner(alias.name, modules), node.lineno)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    parts = package.split(".")
                    base_parts = parts[: len(parts) - node.level + 1]
                    base = ".".join(base_parts + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                if base.split(".")[0] != "fgslam":
                    continue
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    add(sub if sub in modules else _owner(base, modules), node.lineno)
        graph[name] = edges
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))
    return out


def _cycle_in(component: list[str], graph: Graph, edges: dict[str, set[str]]) -> str:
    """One cycle through a component's first module, each arrow with the line that makes it."""
    members = set(component)
    start = component[0]
    prev: dict[str, str] = {}
    queue = deque([start])
    while queue:
        u = queue.popleft()
        for w in sorted(edges[u] & members):
            if w == start:
                path = [u]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                path.reverse()
                hops = [f"{a} ({graph[a][b][0]})" for a, b in zip(path, [*path[1:], start], strict=True)]
                return " -> ".join([*hops, start])
            if w not in prev and w != start:
                prev[w] = u
                queue.append(w)
    return " <-> ".join(component)


def _edges(graph: Graph, drop: set[tuple[str, str]]) -> dict[str, set[str]]:
    """The graph's arrows without ``drop``."""
    return {a: {b for b in targets if (a, b) not in drop} for a, targets in graph.items()}


def test_graph_sees_every_kind_of_import() -> None:
    graph = import_graph()
    # top level; inside a function; under TYPE_CHECKING; ``from package import submodule``
    assert "fgslam.errors" in graph["fgslam.io.logformat"]
    assert "fgslam.frontend.vo2016" in graph["fgslam.backend.run"]
    assert "fgslam.io.logformat" in graph["fgslam.backend.ekf"]
    assert "fgslam.drivers.mavlink" in graph["fgslam.drivers"]
    assert set(graph["fgslam.drivers.mavlink"]) >= {"fgslam.drivers.mavlink.frames", "fgslam.drivers.mavlink.tlog"}


def test_no_import_cycles() -> None:
    graph = import_graph()
    edges = _edges(graph, PENDING_EDGES)
    cycles = strongly_connected(edges)
    assert not cycles, "import cycles in fgslam:\n" + "\n".join(
        f"  {', '.join(c)}: {_cycle_in(c, graph, edges)}" for c in cycles)


def _path_into_sim(graph: Graph, start: str) -> str | None:
    """The shortest import chain from ``start`` into fgslam.sim that does not go through the config composer."""
    prev: dict[str, str] = {}
    queue = deque([start])
    while queue:
        u = queue.popleft()
        for w in sorted(graph[u]):
            if w in prev or w == start or w == CONFIG_COMPOSER:
                continue
            prev[w] = u
            if w.split(".")[:2] == ["fgslam", "sim"]:
                chain = [w]
                while chain[-1] != start:
                    chain.append(prev[chain[-1]])
                chain.reverse()
                return " -> ".join(f"{a} ({graph[a][b][0]})" for a, b in zip(chain, chain[1:], strict=False)) \
                    + f" -> {w}"
            queue.append(w)
    return None


def test_no_arrow_into_the_simulator() -> None:
    """Neither directly nor through another module (except the config composer) do these parts reach fgslam.sim."""
    graph = import_graph()
    found = [c for m in sorted(graph) if m.startswith(NO_SIM_PREFIXES) and (c := _path_into_sim(graph, m))]
    assert not found, "arrows into fgslam.sim:\n" + "\n".join(f"  {c}" for c in found)


MAT = "ardrone2_tud_optitrack/getExpData10_29_25.mat"

_READ_TUD = """
import itertools, json, sys
from fgslam.io.tud import TudFlightReader
reader = TudFlightReader(sys.argv[1])
rows = list(itertools.islice(reader.stream(), 20))
print(json.dumps({"rows": len(rows), "gtsam": sorted(m for m in sys.modules if m.split(".")[0] == "gtsam")}))
"""

_CLI = """
import json, sys
from fgslam.cli import app
try:
    app(sys.argv[1:], standalone_mode=False)
finally:
    print(json.dumps({"gtsam": sorted(m for m in sys.modules if m.split(".")[0] == "gtsam")}))
"""


@pytest.fixture
def tud_mat(datasets_dir: Path) -> Path:
    path = datasets_dir / MAT
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


def _run(code: str, *args: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_reading_a_tud_mat_does_not_import_gtsam(tud_mat: Path) -> None:
    out = _run(_READ_TUD, str(tud_mat))
    assert out["rows"] == 20
    assert out["gtsam"] == [], "reading the TU Delft .mat imported gtsam (python -X importtime shows by whom)"


@pytest.mark.parametrize("command", ["dataset-info", "convert"])
def test_tud_commands_do_not_import_gtsam(tud_mat: Path, tmp_path: Path, command: str) -> None:
    args = [command, str(tud_mat)] + (["--out", str(tmp_path / "log")] if command == "convert" else ["--json"])
    assert _run(_CLI, *args)["gtsam"] == [], f"fgslam {command} on the TU Delft .mat imported gtsam"
