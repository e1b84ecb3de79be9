"""The package's imports point down only: no circle, no import from a lower layer to a higher one
(layers: the ``layers`` block of docs/architecture.md). Imports inside functions count."""
from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def layers() -> dict[str, int]:
    text = (ROOT / "docs" / "architecture.md").read_text()
    block = re.search(r"^```layers\n(.*?)^```", text, re.M | re.S)
    assert block, "docs/architecture.md has no ```layers block"
    out = {}
    for line in block.group(1).splitlines():
        if line.strip():
            level, *prefixes = line.split()
            out.update((p, int(level)) for p in prefixes)
    return out


def modules() -> dict[str, Path]:
    out = {}
    for p in sorted((ROOT / "kbr").rglob("*.py")):
        parts = p.relative_to(ROOT).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The kbr modules ``name`` imports (``from a import b`` counts as a.b when that is a module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            found.update(f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names)
    out = set()
    for mod in found:
        while mod and mod not in known:          # kbr.nets.DepthNet -> kbr.nets
            mod = mod.rpartition(".")[0]
        if mod.startswith("kbr") and mod != name:
            out.add(mod)
    return out


def layer_of(name: str, table: dict[str, int]) -> int:
    if name == "kbr":
        return table["kbr"]
    best = max((p for p in table if p != "kbr" and (name == p or name.startswith(p + "."))), key=len, default=None)
    assert best is not None, f"{name} is in no layer of docs/architecture.md"
    return table[best]


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in g[v]:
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    assert circles(graph()) == []


def test_imports_point_down_only():
    table, g = layers(), graph()
    up = [f"{a} (layer {layer_of(a, table)}) imports {b} (layer {layer_of(b, table)})"
          for a, deps in sorted(g.items()) for b in sorted(deps) if layer_of(b, table) > layer_of(a, table)]
    assert up == []


def test_the_checker_finds_a_circle_and_an_upward_import():
    g = {"kbr.io": {"kbr.cli.train"}, "kbr.cli.train": {"kbr.io"}, "kbr.geometry": set()}
    assert circles(g) == [["kbr.cli.train", "kbr.io"]]
    table = layers()
    assert layer_of("kbr.cli.train", table) > layer_of("kbr.io", table)
    assert layer_of("kbr.eval.metrics", table) < layer_of("kbr.eval.pipeline", table)   # longest prefix wins


def test_no_module_over_420_lines():
    """One job per module: none grows past ~400 lines."""
    long = {str(p.relative_to(ROOT)): n for p in modules().values() if (n := len(p.read_text().splitlines())) > 420}
    assert long == {}
