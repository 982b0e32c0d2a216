"""The package layout as a property: no import cycles, dependencies pointing one way.

The import graph is read from the source (every ``import`` and ``from ... import``,
including the lazy ones inside functions and ``TYPE_CHECKING`` blocks), so a cycle that
only a lazy import hides is still found.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"planner": "columba.planner", "gcs": "columba.gcs", "vehicle_sim": "columba.vehicle_sim"}

# Third-party or stdlib modules that mean I/O, a network, a clock or a display.
IO_MODULES = ("socket", "selectors", "threading", "time", "zenoh", "mavsdk", "pymavlink", "matplotlib",
              "asyncio", "subprocess", "sqlite3", "logging")


def _modules() -> dict[str, Path]:
    found: dict[str, Path] = {}
    for folder, name in PACKAGES.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            found[".".join([name, *parts])] = path
    return found


MODULES = _modules()


def _imports(module: str, path: Path) -> set[str]:
    """Every module named by an import in ``path`` (absolute names)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.add(target)
            # ``from pkg import submodule`` imports the submodule too
            for alias in node.names:
                if f"{target}.{alias.name}" in MODULES:
                    out.add(f"{target}.{alias.name}")
    return out


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        deps = set()
        for target in _imports(module, path):
            # importing a.b.c also runs a and a.b: count the deepest known module
            while target and target not in MODULES:
                target = target.rpartition(".")[0]
            if target and target != module:
                deps.add(target)
        graph[module] = deps
    return graph


GRAPH = _graph()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def _all_imports(prefix: str) -> dict[str, set[str]]:
    return {m: _imports(m, p) for m, p in MODULES.items() if m == prefix or m.startswith(prefix + ".")}


def test_the_graph_is_read() -> None:
    # guards the test itself: a graph with no edges would pass every rule below
    assert len(MODULES) > 60
    assert "columba.planner.mission.feasibility" in GRAPH["columba.planner.mission.loading"]
    assert "columba.planner.swarm.control" in GRAPH["columba.planner.swarm.simulation"]
    # a lazy import inside a function counts
    assert "columba.planner.tube_query" in GRAPH["columba.planner.tube"]


def test_no_import_cycles() -> None:
    assert _cycles(GRAPH) == []


def test_the_cycle_finder_finds_cycles() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


@pytest.mark.parametrize(
    ("package", "may_use"),
    [
        # the pure core: nothing of the service or the simulator
        ("columba.planner", ("columba.planner",)),
        # the MAVLink wire format: a leaf, shared by the simulator and the daemon's monitor
        ("columba.gcs.mavlink", ()),
        # the simulator stands in for PX4: the vehicle model and the wire format only
        ("columba.vehicle_sim", ("columba.vehicle_sim", "columba.planner", "columba.gcs.mavlink")),
        # the agent shares only the protocol (its security and the admission of states; the
        # clock, sessions, logging) with the daemon
        ("columba.gcs.agent", ("columba.gcs.agent", "columba.planner", "columba.gcs.protocol",
                               "columba.gcs.security", "columba.gcs.admission",
                               "columba.gcs.clock", "columba.gcs.zenoh_session", "columba.gcs.logs")),
        # the daemon knows nothing of the agent's internals (it serves the web view)
        ("columba.gcs.daemon", ("columba.gcs.daemon", "columba.planner", "columba.gcs.protocol",
                                "columba.gcs.security", "columba.gcs.admission",
                                "columba.gcs.clock", "columba.gcs.zenoh_session", "columba.gcs.mavlink",
                                "columba.gcs.logs", "columba.gcs.web")),
        # the web view observes the daemon through what it is handed, importing none of it
        ("columba.gcs.web", ("columba.gcs.web", "columba.planner", "columba.gcs.mavlink")),
    ],
)
def test_dependencies_point_one_way(package: str, may_use: tuple[str, ...]) -> None:
    bad = {}
    for module, deps in GRAPH.items():
        if module != package and not module.startswith(package + "."):
            continue
        wrong = sorted(d for d in deps if not any(d == ok or d.startswith(ok + ".") for ok in may_use)
                       and not (d == package or d.startswith(package + ".")))
        if wrong:
            bad[module] = wrong
    assert bad == {}


def test_planner_layers() -> None:
    """mission <- path <- swarm; the schema depends on nothing of Columba."""
    def deps(prefix: str) -> set[str]:
        return {d for m, ds in GRAPH.items() if m.startswith(prefix) for d in ds}

    assert not {d for d in deps("columba.planner.mission.schema") if d.startswith("columba.")}
    assert not {d for d in deps("columba.planner.path") if d.startswith("columba.planner.swarm")}
    assert not {d for d in deps("columba.planner.mission") if d.startswith("columba.planner.swarm")}


def test_the_pure_core_does_no_io() -> None:
    used = {m: sorted(t for t in ts if t.split(".")[0] in IO_MODULES) for m, ts in _all_imports("columba.planner").items()}
    assert {m: ts for m, ts in used.items() if ts} == {}


def _readme_map() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    start = text.index("## Layout")
    block = text[start:].split("```", 2)[1]
    return block


def test_the_readme_map_names_every_package_and_only_real_paths() -> None:
    block = _readme_map()
    packages = sorted({str(p.parent.relative_to(REPO)) for folder in PACKAGES
                       for p in (REPO / folder).rglob("__init__.py")})
    named = set()
    parent = ""
    for line in block.splitlines():
        if not line.strip() or line.startswith(" " * 10):  # blank, or a continued description
            continue
        words = line.split()
        heads = [words[0]]
        for w in words[1:]:  # a comma-separated list of names, then the description
            if not heads[-1].endswith(","):
                break
            heads.append(w)
        for head in heads:
            name = head.rstrip(",").rstrip("/")
            if not line.startswith(" "):
                parent = path = name
            else:
                path = f"{parent}/{name}"
            assert (REPO / path).exists(), f"README's layout map names {path}, which does not exist"
            named.add(path)
    assert [p for p in packages if p not in named] == []
