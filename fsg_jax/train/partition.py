"""Trainable / frozen partition of the per-module variable trees (big_vision's freezing by structure).

Variables are ``{module: {'params': ..., 'batch_stats': ...}}``. Each leaf is named
``module/path/to/leaf`` (the collection left out) and is frozen when its module is one of the stage's
frozen modules or the name matches a freeze regex. `split` returns two trees of the same layout holding
disjoint leaves; `merge` puts them back together. Every leaf lands in exactly one of them (asserted).
"""

from __future__ import annotations

import re
from typing import Iterable

from flax import traverse_util


def leaf_name(path: tuple) -> str:
    module, _collection, *rest = path
    return "/".join((module, *rest))


def frozen_mask(variables: dict, frozen_modules: Iterable[str], patterns: Iterable[str] = ()) -> dict:
    """{flat path: True if frozen} over every leaf of `variables`."""
    frozen_modules = set(frozen_modules)
    regexes = [re.compile(p) for p in patterns]
    flat = traverse_util.flatten_dict(variables)
    return {p: p[0] in frozen_modules or any(r.search(leaf_name(p)) for r in regexes) for p in flat}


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
    return {m: v["params"] for m, v in tree.items() if "params" in v}


def with_params(tree: dict, params: dict) -> dict:
    return {m: {**v, **({"params": params[m]} if m in params else {})} for m, v in tree.items()}


def restrict_like(new: dict, like: dict) -> dict:
    """Leaves of `new` at the paths `like` has (e.g. updated batch stats, trainable leaves only)."""
    fl, fn = traverse_util.flatten_dict(like), traverse_util.flatten_dict(new)
    return traverse_util.unflatten_dict({p: fn.get(p, v) for p, v in fl.items()})


def count(tree: dict) -> int:
    return int(sum(getattr(v, "size", 1) for v in traverse_util.flatten_dict(tree).values()))
