"""Trainable / frozen partition of the variables (big_vision's freezing by structure).

Variables have the one layout of `fsg_jax.models.variables`, ``{collection: {module: ...}}``. Each leaf is
named ``module/path/to/leaf`` (the collection left out) and is frozen when the name matches one of the
experiment's ``train.frozen`` regexes (``^backbone/`` freezes a whole module). `split` returns two trees of the same layout holding disjoint leaves; `merge` puts them
back together. Every leaf lands in exactly one of them (asserted).
"""

from __future__ import annotations

import re
from typing import Iterable

from flax import traverse_util

from fsg_jax.models.variables import leaf_name, module_of


def frozen_mask(variables: dict, patterns: Iterable[str]) -> dict:
    """{flat path: True if frozen} over every leaf of `variables`; a regex that matches no leaf is an error."""
    regexes = [re.compile(p) for p in patterns]
    names = {p: leaf_name(p) for p in traverse_util.flatten_dict(variables)}
    unused = [r.pattern for r in regexes if not any(r.search(n) for n in names.values())]
    if unused:
        raise ValueError(f"config.train.frozen: {unused} match(es) no variable of the stage's modules "
                         f"({', '.join(sorted({module_of(p) for p in names}))})")
    return {p: any(r.search(n) for r in regexes) for p, n in names.items()}


def frozen_modules(modules: Iterable[str], patterns: Iterable[str]) -> list[str]:
    """The modules a pattern freezes whole (one that matches the bare prefix ``module/``, e.g. ``^backbone/``),
    read from the config alone (before any variable exists)."""
    regexes = [re.compile(p) for p in patterns]
    return [m for m in modules if any(r.search(f"{m}/") for r in regexes)]


def trainable_modules(mask: dict) -> set[str]:
    """Modules with at least one trainable leaf."""
    return {module_of(p) for p, frozen in mask.items() if not frozen}


def split(variables: dict, mask: dict) -> tuple[dict, dict]:
    """(trainable, frozen) nested trees; `mask` from `frozen_mask`."""
    flat = traverse_util.flatten_dict(variables)
    if set(flat) != set(mask):
        raise ValueError("the freeze mask does not cover the variables (built for another model?)")
    train = {p: v for p, v in flat.items() if not mask[p]}
    frozen = {p: v for p, v in flat.items() if mask[p]}
    assert len(train) + len(frozen) == len(flat)
    return traverse_util.unflatten_dict(train), traverse_util.unflatten_dict(frozen)


def merge(*trees: dict) -> dict:
    flat: dict = {}
    for t in trees:
        for p, v in traverse_util.flatten_dict(t).items():
            if p in flat:
                raise ValueError(f"leaf {leaf_name(p)} is both trainable and frozen")
            flat[p] = v
    return traverse_util.unflatten_dict(flat)


def params_of(tree: dict) -> dict:
    """{module: params} of a variables tree (the optimizer's view: no batch_stats)."""
    return dict(tree.get("params", {}))


def with_params(tree: dict, params: dict) -> dict:
    if "params" not in tree:
        return dict(tree)
    return {**tree, "params": {m: params.get(m, p) for m, p in tree["params"].items()}}


def with_batch_stats(tree: dict, stats: dict) -> dict:
    """`tree` with the running averages of the modules in `stats` ({module: batch_stats}) at the leaves
    `tree` has (e.g. a trainable tree keeps only its trainable batch stats)."""
    if not stats:
        return tree
    return restrict_like({**tree, "batch_stats": {**tree.get("batch_stats", {}), **stats}}, tree)


def restrict_like(new: dict, like: dict) -> dict:
    """Leaves of `new` at the paths `like` has (e.g. updated batch stats, trainable leaves only)."""
    fl, fn = traverse_util.flatten_dict(like), traverse_util.flatten_dict(new)
    return traverse_util.unflatten_dict({p: fn.get(p, v) for p, v in fl.items()})
