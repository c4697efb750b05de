"""The layering the README's architecture section promises: no import cycle between modules or between packages
(every import counts, also those inside functions), and devices/ never imports tracker/."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules() -> dict[str, Path]:
    out = {}
    for top in ("tracker", "devices"):
        for f in (ROOT / top).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The known modules `name` imports; `from pkg import mod` counts as importing pkg.mod."""
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in known] or [base]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (iterative Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on.add(start)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = len(index)
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(graph.get(w, ())))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def _graph():
    known = _modules()
    return known, {n: _imports(n, p, known) for n, p in known.items()}


def _package(name: str, known: dict[str, Path]) -> str:
    return name if known[name].name == "__init__.py" else name.rpartition(".")[0]


def test_no_import_cycle_between_modules():
    known, g = _graph()
    # a package's __init__ that re-exports its own modules is not a cycle
    g = {n: {t for t in ts if not (known[n].name == "__init__.py" and t.startswith(n + "."))
             and not (known[t].name == "__init__.py" and n.startswith(t + "."))} for n, ts in g.items()}
    assert _cycles(g) == []


def test_no_import_cycle_between_packages():
    """Each module counts as its package (tracker/'s own modules as `tracker`); only a package's __init__ may
    import its subpackages without that being an edge back."""
    known, g = _graph()
    pg: dict[str, set[str]] = {}
    why: dict[tuple[str, str], str] = {}
    for n, ts in g.items():
        a = _package(n, known)
        for t in ts:
            b = _package(t, known)
            if a == b or (known[n].name == "__init__.py" and b.startswith(a + ".")):
                continue
            pg.setdefault(a, set()).add(b)
            why.setdefault((a, b), f"{n} -> {t}")
    cycles = _cycles(pg)
    assert cycles == [], [(c, [why[(x, y)] for x in c for y in c if (x, y) in why]) for c in cycles]


def test_devices_knows_nothing_of_tracking():
    known, g = _graph()
    bad = sorted(f"{n} -> {t}" for n, ts in g.items() if n.startswith("devices") for t in ts
                 if t.startswith("tracker"))
    assert bad == []
