"""The import graph of the project's packages, read from their sources with `ast` (nothing is
imported): which project modules each module imports anywhere in it, lazy imports inside
functions included. code_version hashes the modules a run imports (provenance.py), and
tests/test_layout.py checks that the graph has no cycle."""

from __future__ import annotations

import ast
from pathlib import Path


def module_name(path: Path, root: Path) -> str:
    """src/bench/run/app.py under src/ is bench.run.app; a package's __init__.py is the package."""
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules_under(root: Path, packages: tuple[str, ...] | None = None) -> dict[str, Path]:
    """Every module of the packages under `root` (all of them where `packages` is None), by name."""
    tops = [root / name for name in packages] if packages else [root]
    return {module_name(path, root): path for top in tops if top.is_dir() for path in sorted(top.rglob("*.py")) if "__pycache__" not in path.parts}


def imports(path: Path, name: str, modules: set[str]) -> set[str]:
    """The modules of `modules` that `path` (module `name`) imports: `import a.b` and `from a.b import
    c` name a.b, or a.b.c where c is a module itself; a relative import is resolved against the
    module's package."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            found |= {f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names}
    return {module for module in found if module in modules} - {name}


def import_graph(root: Path, packages: tuple[str, ...] | None = None, files: dict[str, Path] | None = None) -> dict[str, set[str]]:
    """{module: the project modules it imports} for the packages under `root` (or the modules
    `files`, modules_under's answer, where the caller has it already)."""
    files = modules_under(root, packages) if files is None else files
    return {name: imports(path, name, set(files)) for name, path in files.items()}


def closure(graph: dict[str, set[str]], starts) -> set[str]:
    """The modules that importing `starts` runs: each one, what it imports, and so on, with every
    package above each (Python runs a package's __init__ before its modules)."""
    seen, todo = set(), [start for start in starts if start in graph]
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        parents = [".".join(module.split(".")[:i]) for i in range(1, module.count(".") + 1)]
        todo += [target for target in (*graph[module], *parents) if target in graph and target not in seen]
    return seen
