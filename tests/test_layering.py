"""The import graph (issue #28): `tools -> simulator -> v2x_mass`, nothing upward, no cycle.

Every import statement counts, the ones inside functions too (a lazy import is still a
dependency). Read from the source with `ast`; nothing is imported.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAYERS = {"v2x_mass": 0, "simulator": 1, "tools": 2}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (resolved to modules, not packages)."""
    files = {_module_name(p): p for top in LAYERS for p in (ROOT / top).rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                # `from pkg import sub` depends on the submodule; `from mod import name` on mod
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base
                         for a in node.names]
            for n in names:
                while n and n not in files:
                    n = n.rpartition(".")[0]
                if n and n != mod:
                    deps.add(n)
        graph[mod] = deps
    return graph


def _cycles(graph):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_upward_import():
    up = [(a, b) for a, deps in import_graph().items() for b in deps
          if LAYERS[b.split(".")[0]] > LAYERS[a.split(".")[0]]]
    assert up == []


def test_no_import_cycle():
    assert _cycles(import_graph()) == []


def test_run_configuration_is_parsed_in_one_place():
    """The fault spec, the profile and insider attacks are parsed by `v2x_mass.config` alone
    (at the edge); no other module calls their parsers (issue #28: a run's faults were parsed 3
    times and its profile 4 times on the way to a vehicle)."""
    parsers = {("channel", "parse"), ("chan", "parse"), ("insider", "parse"),
               ("ins", "parse"), ("paper_shield", "parse_profile")}
    home = {"v2x_mass/config.py", "v2x_mass/channel.py", "v2x_mass/insider.py",
            "v2x_mass/paper_shield.py"}
    calls = []
    for top in LAYERS:
        for path in (ROOT / top).rglob("*.py"):
            rel = str(path.relative_to(ROOT))
            if rel in home:
                continue
            tree = ast.parse(path.read_text(), rel)
            imported = {a.asname or a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                        and (n.module or "").endswith(("paper_shield", "channel", "insider"))
                        for a in n.names if a.name in ("parse", "parse_profile")}
            for n in ast.walk(tree):
                if not isinstance(n, ast.Call):
                    continue
                f = n.func
                if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and \
                        (f.value.id, f.attr) in parsers:
                    calls.append(f"{rel}:{n.lineno}")
                elif isinstance(f, ast.Name) and f.id in imported:
                    calls.append(f"{rel}:{n.lineno}")
    assert calls == []
