"""Trainable / frozen partition of the variables (big_vision's freezing by structure).

Variables have the one layout of `fsg_jax.models.variables`, ``{collection: {module: ...}}``. Each leaf is named ``module/path/to/leaf`` (the
collection left out) and is frozen when its module is one of the stage's frozen modules or the name matches
a freeze regex. `split` returns two trees of the same layout holding disjoint leaves; `merge` puts them
back together. Every leaf lands in exactly one of them (asserted).
"""

from __future__ import annotations

import re
from typing import Iterable

from flax import traverse_util

from fsg_jax.models.variables import leaf_name, module_of


def frozen_mask(variables: dict, frozen_modules: Iterable[str], patterns: Iterable[str] = ()) -> dict:
    """{flat path: True if frozen} over every leaf of `variables`."""
    frozen_modules = set(frozen_modules)
    regexes = [re.compile(p) for p in patterns]
    flat = traverse_util.flatten_dict(variables)
    return {p: module_of(p) in frozen_modules or any(r.search(leaf_name(p)) for r in regexes) for p in flat}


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
