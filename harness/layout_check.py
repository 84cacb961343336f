"""The package layout's import rules, checked statically (``python -m harness.layout_check``).

* ``common`` is the library: it imports no process package and not the harness;
* a process package (``plant_proc``, ``slave_proc``, ``master_proc``) imports ``common``
  only: not the harness, not another process package;
* no import circle between the top-level packages, nor between modules.

Every import counts: at module level or inside a function, relative ones resolved, and
``__import__`` / ``importlib.import_module`` of a literal name.  Exit status 0 when the tree
keeps the rules, 1 otherwise (one line per broken rule).
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

LIBRARY = "common"
HARNESS = "harness"
PROCESSES = ("plant_proc", "slave_proc", "master_proc")
PACKAGES = (LIBRARY, *PROCESSES, HARNESS)
ROOT = Path(__file__).resolve().parent.parent


def _imported(tree: ast.AST, package: str, module: str) -> list[tuple[str, int]]:
    """(imported module name, line) of every import in a module's tree."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:                       # relative: from the module's own package
                parts = f"{package}.{module}".split(".")[:-node.level]
                base = ".".join(parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            out.append((base, node.lineno))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            f = node.func
            name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            if name in ("__import__", "import_module"):
                out.append((node.args[0].value, node.lineno))
    return out


def imports(root: Path = ROOT) -> list[tuple[str, str, str, int]]:
    """(importing package, path, imported top-level package, line) for every import of one
    of ``PACKAGES`` by a module of another one."""
    found = []
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            rel = f.relative_to(root / pkg).with_suffix("")
            module = ".".join(rel.parts)
            tree = ast.parse(f.read_text(), str(f))
            for name, line in _imported(tree, pkg, module):
                top = name.split(".")[0]
                if top in PACKAGES and top != pkg:
                    found.append((pkg, str(f.relative_to(root)), top, line))
    return found


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of a package graph (each once, from its smallest name)."""
    out = []

    def walk(path):
        for nxt in sorted(edges.get(path[-1], ())):
            if nxt == path[0]:
                out.append(path[:])
            elif nxt not in path and nxt > path[0]:
                walk(path + [nxt])

    for start in sorted(edges):
        walk([start])
    return out


def module_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project's modules it imports (``from pkg import mod`` counts as an
    import of ``pkg.mod`` when that is a module; a package's ``__init__`` is the package)."""
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = f.relative_to(root).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        pkg, _, module = m.partition(".")
        tree = ast.parse(f.read_text(), str(f))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    here = m.split(".") if f.name == "__init__.py" else m.split(".")[:-1]
                    base_parts = here[:len(here) - (node.level - 1)]
                    base = ".".join(base_parts + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for n in names:
                while n and n not in mods:           # a name inside a module: the module
                    n = n.rpartition(".")[0]
                if n and n != m:
                    edges[m].add(n)
    return edges


def module_circles(root: Path = ROOT) -> list[list[str]]:
    """The groups of modules that import each other in a circle (strongly connected
    components of more than one module, Tarjan's algorithm), each sorted."""
    edges = module_graph(root)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def violations(root: Path = ROOT) -> list[str]:
    """One line per broken rule; empty when the layout holds."""
    bad = []
    edges: dict[str, set[str]] = {}
    for pkg, path, top, line in imports(root):
        edges.setdefault(pkg, set()).add(top)
        if pkg == LIBRARY:
            bad.append(f"{path}:{line}: the library imports {top} (common imports only itself)")
        elif pkg in PROCESSES and top != LIBRARY:
            bad.append(f"{path}:{line}: process package {pkg} imports {top} (only common is allowed)")
    for c in _cycles(edges):
        bad.append("import circle between packages: " + " -> ".join(c + [c[0]]))
    for c in module_circles(root):
        bad.append("import circle between modules: " + " <-> ".join(c))
    return bad


def main(argv=None) -> int:
    root = Path(argv[0]) if argv else ROOT
    bad = violations(root)
    for line in bad:
        print(line)
    if not bad:
        print(f"layout ok: {', '.join(PACKAGES)} (library -> process packages -> harness, no circles between packages or modules)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
