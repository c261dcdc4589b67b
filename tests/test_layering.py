"""The import graph (issue #28): `tools -> simulator -> v2x_mass`, nothing upward, no cycle.

Every import statement counts, the ones inside functions too (a lazy import is still a
dependency). Read from the source with `ast`; nothing is imported.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAYERS = {"v2x_mass": 0, "simulator": 1, "tools": 2}       # folders, lowest first


def _module_name(path: Path) -> str:
    """The import name of a source file: the folders simulator/ and tools/ are the packages
    v2x_mass.simulator and v2x_mass.tools (pyproject's package-dir)."""
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    if parts[0] in ("simulator", "tools"):
        parts = ["v2x_mass", *parts]
    return ".".join(parts)


def _layer(module: str) -> int:
    parts = module.split(".")
    return LAYERS[parts[1]] if len(parts) > 1 and parts[1] in ("simulator", "tools") else 0


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (resolved to modules, not packages)."""
    files = {_module_name(p): p for top in LAYERS for p in (ROOT / top).rglob("*.py")
             if "reference_env" not in p.parts}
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
    up = [(a, b) for a, deps in import_graph().items() for b in deps if _layer(b) > _layer(a)]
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


def test_the_install_has_one_top_level_name():
    """`pip install` puts v2x_mass alone in site-packages: no generic `simulator` or `tools`
    (they install as v2x_mass.simulator and v2x_mass.tools), and outside the repository those
    names do not import."""
    import subprocess
    import sys
    import tempfile
    from importlib.metadata import distribution
    assert distribution("v2x-mass").read_text("top_level.txt").split() == ["v2x_mass"]
    with tempfile.TemporaryDirectory() as away:
        p = subprocess.run([sys.executable, "-c", "import importlib.util as u; "
                            "print([u.find_spec(n) is None for n in ('simulator', 'tools')], "
                            "u.find_spec('v2x_mass.simulator.runner') is not None)"],
                           cwd=away, capture_output=True, text=True, env={"PATH": ""})
        assert p.stdout.split() == ["[True,", "True]", "True"], p.stderr


def test_no_module_imports_the_folders_by_their_own_names():
    """Every import of the simulator and tools names the package v2x_mass.simulator or
    v2x_mass.tools (the bare names would import in the repository only, a second copy)."""
    bare = []
    for top in LAYERS:
        for path in (ROOT / top).rglob("*.py"):
            if "reference_env" in path.parts:
                continue
            for n in ast.walk(ast.parse(path.read_text(), str(path))):
                names = ([a.name for a in n.names] if isinstance(n, ast.Import) else
                         [n.module or ""] if isinstance(n, ast.ImportFrom) and not n.level else [])
                bare += [f"{path.relative_to(ROOT)}:{n.lineno}" for x in names
                         if x.split(".")[0] in ("simulator", "tools")]
    assert bare == []


def test_no_cli_module_is_over_300_lines():
    """The CLI is a package of small modules, one per command or group (issue #28)."""
    long = {p.name: n for p in (ROOT / "tools" / "cli").glob("*.py")
            if (n := len(p.read_text().splitlines())) > 300}
    assert long == {}


def test_every_mutant_plants_in_a_copy_that_imports_itself(tmp_path):
    """Each planted bug of `bench mutants` still finds its text (once) after code moves, and a
    copy of the tree imports its own modules, not the development install's (a mutant in
    simulator/ or tools/ would otherwise never run)."""
    import os
    import subprocess
    import sys

    from v2x_mass.tools import mutants

    mutants._copy_tree(tmp_path)
    for m in mutants.MUTANTS:
        top, _, rest = m.module.partition("/")
        src = (tmp_path / mutants._LAYOUT[top] / rest).read_text()
        assert src.count(m.old) == 1, m.name
    code = ("import v2x_mass.simulator.invariants as a, v2x_mass.tools.mutants as b, "
            "v2x_mass.vehicle as c; print(a.__file__, b.__file__, c.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, env=dict(os.environ, PYTHONPATH=str(tmp_path)))
    assert out.returncode == 0, out.stderr
    assert all(f.startswith(str(tmp_path)) for f in out.stdout.split()), out.stdout
