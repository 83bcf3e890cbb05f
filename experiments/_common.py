"""Shared helper of the experiment configs (not a config itself): the variant parser."""

from __future__ import annotations


def parse_arg(arg: str | None) -> tuple[str | None, dict]:
    """'quick' / 'quick,fold=2' / None -> (variant, {key: value})."""
    variant, kv = None, {}
    for part in filter(None, (arg or "").split(",")):
        if "=" in part:
            k, v = part.split("=", 1)
            kv[k.strip()] = v.strip()
        else:
            variant = part.strip()
    return variant, kv
