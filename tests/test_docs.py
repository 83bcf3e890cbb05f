"""docs/fidelity.md cites our code by name (`path::qualified.name`, `experiments/x.py::section.key`): every
citation resolves in the tree as it is."""

from __future__ import annotations

import ast
import importlib.util
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
CITE = re.compile(r"`((?:fsg_jax|experiments|benchmarks|tools)/[\w/]+\.py|Makefile)(?:::([\w.-]+))?`")


def defined_names(path: pathlib.Path) -> set[str]:
    """Qualified names of a module's functions, classes, methods and module-level assignments."""
    names: set[str] = set()

    def walk(node, prefix):
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(prefix + ch.name)
                walk(ch, prefix + ch.name + ".")
            elif isinstance(ch, (ast.Assign, ast.AnnAssign)) and prefix.count(".") <= 1:
                targets = ch.targets if isinstance(ch, ast.Assign) else [ch.target]
                for t in targets:
                    for n in (t.elts if isinstance(t, ast.Tuple) else [t]):
                        if isinstance(n, ast.Name):
                            names.add(prefix + n.id)

    walk(ast.parse(path.read_text()), "")
    return names


def make_targets(path: pathlib.Path) -> set[str]:
    return set(re.findall(r"^([\w.-]+):", path.read_text(), flags=re.M))


def config_keys(path: pathlib.Path) -> set[str]:
    """Dotted keys of an experiment's config, paper and :quick settings together."""
    spec = importlib.util.spec_from_file_location(f"_exp_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    keys: set[str] = set()

    def walk(d, prefix):
        for k, v in d.items():
            keys.add(prefix + k)
            if hasattr(v, "items"):
                walk(v, prefix + k + ".")

    for arg in (None, "quick"):
        walk(module.get_config(arg), "")
    return keys


def citations() -> list[tuple[str, str | None]]:
    text = (ROOT / "docs" / "fidelity.md").read_text()
    return sorted(set(CITE.findall(text)))


def test_fidelity_cites_our_code_by_names_that_exist():
    cites = citations()
    assert len(cites) > 50  # the table cites our side throughout
    missing, cache = [], {}
    for path, name in cites:
        file = ROOT / path
        if not file.is_file():
            missing.append(f"{path} (no such file)")
            continue
        if not name:
            continue
        if path not in cache:
            cache[path] = (make_targets(file) if path == "Makefile" else config_keys(file)
                           if path.startswith("experiments/") else defined_names(file))
        if name not in cache[path]:
            missing.append(f"{path}::{name}")
    assert not missing, "docs/fidelity.md cites names that do not exist:\n" + "\n".join(missing)


def test_fidelity_cites_no_line_numbers_of_ours():
    text = (ROOT / "docs" / "fidelity.md").read_text()
    assert not re.findall(r"(?:(?:fsg_jax|experiments|benchmarks)/[\w/]+\.py|Makefile):\d", text)
