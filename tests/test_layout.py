"""The floor plan (docs/layout.md): the import graph of src/ (bench.tracking.imports, which
code_version also reads) has no cycle, between modules or between the rooms of bench/, and no
module or folder outgrows what a reader holds in their head."""

from __future__ import annotations

from pathlib import Path

from bench.tracking.imports import closure, import_graph

SRC = Path(__file__).resolve().parents[1] / "src"
MAX_LINES = 330  # "a file past ~300 lines wants splitting along its seams"
MAX_MODULES = 11  # per folder, __init__.py included
# The rooms of bench/ in docs/layout.md's order: each imports only rooms before it (and data, models).
ROOMS = [
    "bench.errors", "bench.quiet", "bench.config", "bench.tracking", "bench.run", "bench.report", "bench.sweep", "bench.evaluate",
    "bench.extend", "bench.control", "bench.export", "bench.perf", "bench.__main__",
]  # fmt: skip


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Each strongly connected component of more than one node (Tarjan's algorithm), sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


def room(module: str) -> str:
    """The room of a module: bench.run.app is in bench.run; a top-level module of bench (bench.errors)
    or of data and models is its own room, so that data's worlds and models stay apart too."""
    parts = module.split(".")
    return ".".join(parts[:2]) if len(parts) > 2 or parts[0] != "bench" else module


def test_the_graph_sees_a_cycle(tmp_path):
    for name, text in {"a/__init__.py": "", "a/x.py": "from a.y import f\n", "a/y.py": "def f():\n    from a import x\n", "a/z.py": "from . import y\n"}.items():
        (tmp_path / name).parent.mkdir(exist_ok=True)
        (tmp_path / name).write_text(text)
    graph = import_graph(tmp_path)
    assert graph["a.z"] == {"a.y"}
    assert cycles(graph) == [["a.x", "a.y"]]
    assert closure(graph, ["a.z"]) == {"a.z", "a.y", "a.x", "a"}  # a lazy import, and the package above


def test_no_import_cycle_between_modules():
    assert cycles(import_graph(SRC)) == []


def test_no_import_cycle_between_rooms():
    rooms: dict[str, set[str]] = {}
    for module, targets in import_graph(SRC).items():
        rooms.setdefault(room(module), set()).update(room(target) for target in targets)
    assert cycles({name: targets - {name} for name, targets in rooms.items()}) == []


def test_each_room_imports_only_rooms_before_it():
    later = set()
    for module, targets in import_graph(SRC).items():
        if module.startswith("bench.") and module != "bench":
            mine = ROOMS.index(room(module))
            later |= {(module, target) for target in targets if target.startswith("bench.") and ROOMS.index(room(target)) > mine}
    assert later == set()
    assert {room(module) for module in import_graph(SRC) if module.startswith("bench.")} == set(ROOMS), "a new room gets its place in ROOMS and docs/layout.md"


def test_models_and_worlds_stay_apart():
    """docs/contract.md's dependency rule: models and data never import bench, nor each other."""
    for module, targets in import_graph(SRC).items():
        top = module.split(".")[0]
        if top in ("models", "data"):
            assert not {t for t in targets if t.split(".")[0] != top}, module


def test_no_module_or_folder_too_large():
    long = {str(path.relative_to(SRC)): n for path in SRC.rglob("*.py") if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert long == {}
    crowded = {str(folder.relative_to(SRC)): n for folder in [SRC, *(p for p in SRC.rglob("*") if p.is_dir() and p.name != "__pycache__")] if (n := len(list(folder.glob("*.py")))) > MAX_MODULES}
    assert crowded == {}
