"""Walk kdto's imports and report import cycles and layering violations.

    python tools/import_graph.py            # cycles and the layer rule; exit 1 on any
    python tools/import_graph.py --edges    # also print every edge (module -> module)

Every `import` / `from ... import` of a kdto module is an edge, at module level and inside
functions alike (a lazy import that closes a cycle is still a cycle in the design).  A name
imported from a package resolves to its submodule when one exists.  The implicit import of a
module's parent packages is not counted (every module would otherwise depend on
`kdto/__init__.py`).  The layer rules: no module of the generic library (`kdto`, outside
`kdto.detumble`) imports `kdto.detumble` or `mujoco`, and the client imports no private module
(`kdto._*`) of the library.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "kdto"
CLIENT = "kdto.detumble"


def modules() -> dict[str, Path]:
    out = {}
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, mods: dict) -> str | None:
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def edges(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the kdto modules it imports; plus a pseudo-module "mujoco" for MuJoCo."""
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                targets = [
                    f"{src}.{a.name}" if f"{src}.{a.name}" in mods else src for a in node.names
                ]
            for t in targets:
                if t == "mujoco" or t.startswith("mujoco."):
                    graph[mod].add("mujoco")
                elif t == "kdto" or t.startswith("kdto."):
                    r = _resolve(t, mods)
                    if r is not None and r != mod:
                        graph[mod].add(r)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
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

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def layer_violations(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    bad = []
    for mod, deps in graph.items():
        if mod == CLIENT or mod.startswith(CLIENT + "."):
            continue
        for d in deps:
            if d == "mujoco" or d == CLIENT or d.startswith(CLIENT + "."):
                bad.append((mod, d))
    return sorted(bad)


def private_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports by the client of the generic library's private modules (a name with a leading
    underscore): the client uses the public API only."""
    bad = []
    for mod, deps in graph.items():
        if not (mod == CLIENT or mod.startswith(CLIENT + ".")):
            continue
        for d in deps:
            if d == CLIENT or d.startswith(CLIENT + ".") or d == "mujoco":
                continue
            if any(part.startswith("_") for part in d.split(".")):
                bad.append((mod, d))
    return sorted(bad)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edges", action="store_true", help="print every edge")
    args = ap.parse_args(argv)
    graph = edges(modules())
    if args.edges:
        for mod in sorted(graph):
            for d in sorted(graph[mod]):
                print(f"{mod} -> {d}")
    cyc, bad, private = cycles(graph), layer_violations(graph), private_imports(graph)
    n_edges = sum(len(v) for v in graph.values())
    print(f"{len(graph)} modules, {n_edges} import edges")
    for c in cyc:
        print("cycle:", " <-> ".join(c))
    for mod, d in bad:
        print(f"layer violation: {mod} (generic library) imports {d}")
    for mod, d in private:
        print(f"private import: {mod} (client) imports {d}")
    if not cyc and not bad and not private:
        print(
            "no import cycle; the generic library imports neither kdto.detumble nor mujoco; "
            "the client imports no private module of the library"
        )
    return 1 if cyc or bad or private else 0


if __name__ == "__main__":
    sys.exit(main())
