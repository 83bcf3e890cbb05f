"""The package's layers only look down and its modules import no cycle (function-local imports included).

Pure `ast`: every ``import`` / ``from ... import`` statement of every module (at any depth, so imports inside
functions count) and every ``importlib.import_module("<literal>")`` becomes an edge module -> module.
Layers, lowest first (a module may import its own package and anything ranked strictly lower; nothing at
the same rank in another package, nothing higher):

  0 helpers  the package itself and the small top-level modules that import nothing of ours
  1 data     host-side I/O and labels
  2 models   Flax modules
  3 train, inference, baselines (side by side: none imports another)
  4 eval
  5 sim
  6 demo
  7 cli      `fsg_jax.cli` and `fsg_jax.predict_cli`
  8 testing  test support: nothing in the package imports it
"""

from __future__ import annotations

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1] / "fsg_jax"
HELPERS = ("fsg_jax", "fsg_jax.malloc_tuning", "fsg_jax.xla_options", "fsg_jax.native")
LAYERS = {  # group (a module or a package) -> rank
    **{h: 0 for h in HELPERS},
    "fsg_jax.data": 1,
    "fsg_jax.models": 2,
    "fsg_jax.train": 3, "fsg_jax.inference": 3, "fsg_jax.baselines": 3,
    "fsg_jax.eval": 4,
    "fsg_jax.sim": 5,
    "fsg_jax.demo": 6,
    "fsg_jax.cli": 7, "fsg_jax.predict_cli": 7,
    "fsg_jax.testing": 8,
}
SAME_GROUP = {"fsg_jax.predict_cli": "fsg_jax.cli"}  # the `fsg-jax predict` subcommand and its dispatcher


def module_files() -> dict[str, pathlib.Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _target(name: str, modules) -> str | None:
    """The module an imported dotted name lands in (its longest prefix that is a module of ours)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(name: str, path: pathlib.Path, modules) -> list[tuple[str, int]]:
    """[(imported module, line)] of one module, in file order."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            # `from pkg import sub` imports the module pkg.sub when there is one, else names of pkg
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names = [node.args[0].value]
        for n in names:
            t = _target(n, modules) if n.split(".")[0] == "fsg_jax" else None
            if t is not None and t != name:
                found.append((t, node.lineno))
    return sorted(set(found), key=lambda e: (e[1], e[0]))


def group_of(module: str) -> str:
    best = max((g for g in LAYERS if module == g or (g != "fsg_jax" and module.startswith(g + "."))), key=len,
               default=None)
    if best is None:
        raise AssertionError(f"{module} is in no layer of tests/test_import_graph.py: add its package to LAYERS")
    return SAME_GROUP.get(best, best)


def graph() -> dict[str, list[tuple[str, int]]]:
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def layer_violations(edges) -> list[str]:
    bad = []
    for src, targets in edges.items():
        gs = group_of(src)
        for dst, line in targets:
            gd = group_of(dst)
            if gs == gd:
                continue
            if gs in HELPERS and gd in HELPERS and gs == "fsg_jax":
                continue  # the package's __init__ may use a helper
            if LAYERS[gd] >= LAYERS[gs] or gs in HELPERS:
                how = "upward" if LAYERS[gd] > LAYERS[gs] else "sideways"
                bad.append(f"{src} (line {line}) imports {dst}: {how} ({gs} is layer {LAYERS[gs]}, {gd} is "
                           f"layer {LAYERS[gd]})")
    return bad


def find_cycle(edges, within=None) -> list[str] | None:
    """One import cycle as [m0, m1, ..., m0] (among the modules `within`, default all), or None."""
    within = set(edges) if within is None else set(within)
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    for root in sorted(within):
        if state.get(root):
            continue
        stack, path = [(root, iter(edges.get(root, ())))], [root]
        state[root] = 1
        while stack:
            node, it = stack[-1]
            dst = next((d for d, _ in it if d in within), None)
            if dst is None:
                state[node] = 2
                stack.pop()
                path.pop()
            elif state.get(dst) == 1:
                return path[path.index(dst):] + [dst]
            elif not state.get(dst):
                state[dst] = 1
                stack.append((dst, iter(edges.get(dst, ()))))
                path.append(dst)
    return None


def all_cycles(edges) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (mutual reachability)."""
    reach = {}
    for m in edges:
        seen, todo = set(), [m]
        while todo:
            for d, _ in edges.get(todo.pop(), ()):
                if d not in seen:
                    seen.add(d)
                    todo.append(d)
        reach[m] = seen
    comps = {frozenset(d for d in reach[m] if m in reach.get(d, ())) | {m} for m in edges if m in reach[m]}
    return [find_cycle(edges, c) for c in sorted(comps, key=sorted)]


def test_finds_every_kind_of_import(tmp_path):
    """The parser sees module-level, function-local, relative and importlib imports (a hand-made package)."""
    pkg = tmp_path / "fsg_jax"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data" / "__init__.py").write_text("")
    (pkg / "data" / "a.py").write_text("import numpy\nfrom fsg_jax.data import b\n")
    (pkg / "data" / "b.py").write_text("def f():\n    from . import c\n    import importlib\n"
                                       "    importlib.import_module('fsg_jax.data.a')\n")
    (pkg / "data" / "c.py").write_text("from fsg_jax.data.b import f as g\n")
    modules = {"fsg_jax": 0, "fsg_jax.data": 0, "fsg_jax.data.a": 0, "fsg_jax.data.b": 0, "fsg_jax.data.c": 0}
    got = {m: imports_of(m, pkg / (m.replace("fsg_jax.", "").replace(".", "/") + ".py"), modules)
           for m in ("fsg_jax.data.a", "fsg_jax.data.b", "fsg_jax.data.c")}
    assert got == {"fsg_jax.data.a": [("fsg_jax.data.b", 2)],
                   "fsg_jax.data.b": [("fsg_jax.data.c", 2), ("fsg_jax.data.a", 4)],
                   "fsg_jax.data.c": [("fsg_jax.data.b", 1)]}
    assert find_cycle(got) == ["fsg_jax.data.b", "fsg_jax.data.c", "fsg_jax.data.b"]
    assert all_cycles(got) == [["fsg_jax.data.b", "fsg_jax.data.c", "fsg_jax.data.b"]]  # one component
    assert all_cycles({"fsg_jax.data.a": [("fsg_jax.data.b", 1)], "fsg_jax.data.b": []}) == []


def test_rules_flag_upward_and_sideways_imports():
    edges = {"fsg_jax.train.losses": [("fsg_jax.inference", 3), ("fsg_jax.data.bins", 4)],
             "fsg_jax.data.rects": [("fsg_jax.models.fsgnet", 9)], "fsg_jax.eval.x": [("fsg_jax.train.y", 1)],
             "fsg_jax.predict_cli": [("fsg_jax.cli", 5)], "fsg_jax.xla_options": [("fsg_jax.data.bins", 2)]}
    assert layer_violations(edges) == [
        "fsg_jax.train.losses (line 3) imports fsg_jax.inference: sideways (fsg_jax.train is layer 3, "
        "fsg_jax.inference is layer 3)",
        "fsg_jax.data.rects (line 9) imports fsg_jax.models.fsgnet: upward (fsg_jax.data is layer 1, "
        "fsg_jax.models is layer 2)",
        "fsg_jax.xla_options (line 2) imports fsg_jax.data.bins: upward (fsg_jax.xla_options is layer 0, "
        "fsg_jax.data is layer 1)"]


def test_layers_only_look_down():
    bad = layer_violations(graph())
    assert not bad, "imports against the layers (data -> models -> train / inference -> eval -> sim / demo / " \
                    "cli):\n  " + "\n  ".join(bad)


def test_no_import_cycles():
    cycles = all_cycles(graph())
    assert not cycles, "import cycles:\n  " + "\n  ".join(" -> ".join(c) for c in cycles)
