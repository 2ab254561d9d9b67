"""The project's import structure: no import cycles among its modules (function-level imports included), navsim_io
free of torch and of the layers above it, the libraries free of the command-line layer."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("navsim_io", "e2e", "demo_cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, name: str) -> set[str]:
    """Every module `path` imports anywhere in its body (absolute names; relative imports resolved)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (a `from pkg import mod` counts as importing pkg.mod)."""
    files = {_module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py") if (ROOT / pkg).is_dir()}
    files.update({f"tools.{p.stem}": p for p in (ROOT / "tools").glob("*.py")})
    graph = {}
    for name, path in files.items():
        graph[name] = {m for m in _imports(path, name) if m in files and m != name}
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return out


def _package_of(module: str) -> str:
    return module.partition(".")[0]


def module_cycles() -> list[list[str]]:
    """Import cycles between modules; a module importing its own package (`navsim_io.pdm` from
    `navsim_io.pdm.scorer`, for `from navsim_io.pdm import ego`) is not counted as depending on the package's
    __init__, which only exposes its modules."""
    graph = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in import_graph().items()}
    return find_cycles(graph)


def test_no_import_cycles():
    assert module_cycles() == []


def test_layers():
    problems = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py") if (ROOT / pkg).is_dir() else ():
            name = _module_name(path)
            for mod in _imports(path, name):
                top = _package_of(mod)
                if pkg == "navsim_io" and top in ("torch", "torchvision", "timm", "e2e", "tools", "demo_cli"):
                    problems.append(f"{name} imports {mod}")
                if pkg == "e2e" and top in ("tools", "demo_cli"):
                    problems.append(f"{name} imports {mod}")
                if pkg == "demo_cli" and top == "tools":
                    problems.append(f"{name} imports {mod}")
    assert problems == []
