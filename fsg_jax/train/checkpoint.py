"""Orbax checkpoints of a stage's work dir: ``params`` / ``opt_state`` / ``meta`` items.

Work-dir layout::

    W/config.json          the resolved config of the run (a resume keeps it)
    W/config_history.jsonl values changed on resume with --allow-config-changes
    W/metrics.jsonl        one JSON object per logged step / validation (the source of truth)
    W/tensorboard/         the same scalars as TensorBoard events
    W/.lock                held by the run writing W (`fsg_jax.data.output_files.hold_lock`)
    W/ckpt/<step>/{params,opt_state,meta}   the latest `max_to_keep` checkpoints (resume)
    W/best/<step>/{params,meta}             the best checkpoint on validation (what later stages load)

``params`` holds every variable of the stage's modules, trainable and frozen, in the one variables layout
``{'params': {module: ...}, 'batch_stats': {module: ...}}`` (`fsg_jax.train.partition`; empty sub-trees
dropped: orbax cannot store them), so a checkpoint is self-contained. Checkpoints written before that
layout, ``{module: {'params', 'batch_stats'}}``, are converted on restore. ``opt_state`` holds the optimizer state's leaves as {'000000': leaf, ...}
(rebuilt on restore with the treedef of a fresh `tx.init`). ``meta`` is JSON: step, stage, model config,
best validation value.

Reading. `restore` takes a manager or a directory (then it opens and closes its own manager, so no orbax
machinery outlives the call). Without an explicit step it falls back from an unreadable newest checkpoint
(truncated array files, garbage ``meta``) to the newest readable one, with one warning naming the broken one.
"""

from __future__ import annotations

import contextlib
import os
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import traverse_util

from fsg_jax.data.output_files import read_json_object
from fsg_jax.models import variables as variables_layout

ITEMS = ("params", "opt_state", "meta")


def prune_empty(tree):
    if isinstance(tree, dict):
        out = {k: prune_empty(v) for k, v in tree.items()}
        return {k: v for k, v in out.items() if not (isinstance(v, dict) and not v)}
    return tree


def manager(directory: str, max_to_keep: int | None, items=ITEMS):
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(directory), options=options, item_names=items)


def opt_leaves(opt_state) -> dict:
    return {f"{i:06d}": leaf for i, leaf in enumerate(jax.tree.leaves(opt_state))}


def save(mngr, step: int, variables: dict, meta: dict, opt_state=None) -> None:
    args = {"params": ocp.args.StandardSave(prune_empty(variables)), "meta": ocp.args.JsonSave(meta)}
    if opt_state is not None:
        args["opt_state"] = ocp.args.StandardSave(opt_leaves(opt_state))
    mngr.save(int(step), args=ocp.args.Composite(**args), force=True)
    mngr.wait_until_finished()


@contextlib.contextmanager
def opened(where, items=ITEMS):
    """`where` as a manager: a manager is used as is; a directory gets one that creates nothing and is
    closed on exit."""
    if not isinstance(where, (str, os.PathLike)):
        yield where
        return
    options = ocp.CheckpointManagerOptions(create=False, enable_async_checkpointing=False)
    mngr = ocp.CheckpointManager(os.path.abspath(where), options=options, item_names=items)
    try:
        yield mngr
    finally:
        mngr.close()


def _restore_step(mngr, step: int, with_opt: bool) -> dict:
    args = {"params": ocp.args.StandardRestore(), "meta": ocp.args.JsonRestore()}
    if with_opt:
        args["opt_state"] = ocp.args.StandardRestore()
    r = mngr.restore(step, args=ocp.args.Composite(**args))
    if not isinstance(r["meta"], dict) or not r["params"]:
        raise ValueError("its meta or params item is empty or not a JSON object")
    out = {"step": int(step), "params": as_layout(jax.tree.map(np.asarray, dict(r["params"]))), "meta": dict(r["meta"])}
    if with_opt:
        out["opt_state"] = dict(r["opt_state"])
    return out


def _reason(err: Exception) -> str:
    text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return text if len(text) <= 300 else text[:300] + " ..."


def set_aside(directory: str, step: int) -> str:
    """Rename the checkpoint of `step` to ``<step>.broken`` (orbax ignores it; a resumed run can save that
    step again); returns the new path."""
    src = os.path.join(directory, str(step))
    dst, k = src + ".broken", 1
    while os.path.exists(dst):
        dst, k = f"{src}.broken{k}", k + 1
    os.rename(src, dst)
    return dst


def restore(mngr, step: int | None = None, with_opt: bool = True, set_aside_broken: bool = False) -> dict:
    """{'step', 'params', 'meta'[, 'opt_state' leaves dict]} of `step` (default: the newest readable one), as
    saved. `mngr` is a manager or a checkpoint directory. An unreadable newest checkpoint is skipped with one
    warning (and, with `set_aside_broken`, renamed by `set_aside`); ValueError naming the directory when no
    checkpoint can be read, FileNotFoundError when there is none."""
    with opened(mngr, ITEMS if with_opt else ("params", "meta")) as m:
        directory = os.fspath(m.directory)
        steps = sorted(m.all_steps(), reverse=True) if step is None else [int(step)]
        if not steps:
            raise FileNotFoundError(f"{directory} holds no checkpoint")
        broken = []
        for s in steps:
            try:
                r = _restore_step(m, s, with_opt)
            except Exception as err:  # noqa: BLE001 - orbax / tensorstore / json raise many types
                broken.append((s, _reason(err)))
                continue
            if broken:
                # with several processes the primary one (process 0) renames; the others read the same steps
                rename = set_aside_broken and jax.process_index() == 0
                moved = [set_aside(directory, b) for b, _ in broken] if rename else []
                note = f"; moved to {', '.join(moved)}" if moved else ""
                print(f"warning: checkpoint {os.path.join(directory, str(broken[0][0]))} cannot be read "
                      f"({broken[0][1]}){' and ' + str(len(broken) - 1) + ' more' if len(broken) > 1 else ''}; "
                      f"using step {s}{note}", file=sys.stderr)
            return r
        raise ValueError(f"checkpoint {os.path.join(directory, str(broken[0][0]))} cannot be read ({broken[0][1]})"
                         + (f"; nor can the {len(broken) - 1} older ones" if len(broken) > 1 else ""))


def as_layout(tree: dict) -> dict:
    """A restored variables tree in the one layout (older checkpoints are ``{module: {collection: ...}}``)."""
    if set(tree) <= set(variables_layout.COLLECTIONS):
        return tree
    return variables_layout.from_modules(tree)


def rebuild_opt_state(template, leaves: dict):
    flat, treedef = jax.tree.flatten(template)
    if len(flat) != len(leaves):
        raise ValueError(f"optimizer state in the checkpoint has {len(leaves)} leaves, this config's optimizer "
                         f"{len(flat)} - was it written with another optimizer or stage?")
    new = [np.asarray(leaves[f"{i:06d}"]) for i in range(len(flat))]
    for i, (a, b) in enumerate(zip(flat, new)):
        if np.shape(a) != np.shape(b):
            raise ValueError(f"optimizer state leaf {i}: checkpoint shape {np.shape(b)} != {np.shape(a)}")
    return jax.tree.unflatten(treedef, new)


def read_workdir_config(workdir: str) -> dict | None:
    """The resolved config a work dir keeps in ``config.json`` (None when it has none); ValueError naming the
    file when it is not a JSON object."""
    return read_json_object(os.path.join(workdir, "config.json"), "the work dir's config")


def has_checkpoint(directory: str) -> bool:
    """Whether `directory` holds at least one (finalized) checkpoint step."""
    if not os.path.isdir(directory):
        return False
    with opened(directory) as m:
        return bool(m.all_steps())


def find_module_checkpoint(path: str) -> tuple[str, str]:
    """Where a stage work dir (best/ then ckpt/: ``('workdir', that directory)``, for `restore`) or a bare
    orbax variables directory (``('variables', path)``) keeps its params."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} (init checkpoint / work dir) does not exist - train that stage first or "
                                f"fix config.init")
    for sub in ("best", "ckpt"):
        d = os.path.join(path, sub)
        if has_checkpoint(d):
            return "workdir", d
    return "variables", path


def restore_workdir(path: str, where: str) -> dict:
    """`restore(where, with_opt=False)` of work dir `path`'s best/ or ckpt/ (`find_module_checkpoint`); a best/
    with no readable step falls back to ckpt/'s newest readable one, with one warning naming both."""
    try:
        return restore(where, with_opt=False)
    except ValueError as err:
        other = os.path.join(path, "ckpt")
        if os.path.basename(os.path.normpath(where)) != "best" or not has_checkpoint(other):
            raise
        try:
            r = restore(other, with_opt=False)
        except ValueError as err2:
            raise ValueError(f"{err}; nor can ckpt/: {err2}") from None
        print(f"warning: {err}; using {other} step {r['step']} (the stage's newest checkpoint, not its best on "
              f"validation)", file=sys.stderr)
        return r


def load_module_variables(path: str, module: str) -> tuple[dict, dict]:
    """(variables of `module`, meta) from an earlier stage's work dir or an `import-weights` directory."""
    kind, where = find_module_checkpoint(path)
    if kind == "workdir":
        r = restore_workdir(path, where)
        held = variables_layout.modules_of(r["params"])
        if module not in held:
            raise ValueError(f"{path}: its checkpoint holds modules {sorted(held)}, not {module!r} "
                             f"(stage {r['meta'].get('stage')!r})")
        return variables_layout.module_variables(r["params"], module), r["meta"]
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            tree = dict(checkpointer.restore(os.path.abspath(where)))
    except Exception as err:  # noqa: BLE001 - orbax raises many types; say what was expected
        raise FileNotFoundError(f"{path} is neither a stage work dir (with best/ or ckpt/) nor an orbax variables "
                                f"checkpoint: {err}") from err
    return jax.tree.map(np.asarray, tree), {}


def check_same_tree(expected: dict, got: dict, what: str) -> None:
    """Raise a clear error when `got` (restored) does not have `expected`'s paths and shapes."""
    fe = {"/".join(p): np.shape(v) for p, v in traverse_util.flatten_dict(prune_empty(expected)).items()}
    fg = {"/".join(p): np.shape(v) for p, v in traverse_util.flatten_dict(prune_empty(got)).items()}
    missing, extra = sorted(set(fe) - set(fg)), sorted(set(fg) - set(fe))
    shapes = [f"{k}: {fg[k]} != {fe[k]}" for k in sorted(set(fe) & set(fg)) if fe[k] != fg[k]]
    if missing or extra or shapes:
        detail = "; ".join(filter(None, [f"missing {missing[:3]}" if missing else "",
                                         f"unexpected {extra[:3]}" if extra else "",
                                         f"shapes {shapes[:3]}" if shapes else ""]))
        raise ValueError(f"{what} does not match this config's model (a checkpoint of another model?): {detail}")


def fsgnet_variables(sources: dict[str, str]) -> dict:
    """`FSGNet` / `Predictor` variables ``{'params': {module: ...}, 'batch_stats': {module: ...}}`` assembled
    from the stage work dirs (or import-weights dirs) in `sources` = {module: path}, e.g.
    ``{'fss': 'runs/fss_fold3', 'backbone': 'runs/backbone', 'angle': 'runs/angle', 'width': 'runs/width',
    'quality': 'runs/quality'}``."""
    out: dict = {}
    for module, path in sources.items():
        out = variables_layout.with_module(out, module, load_module_variables(path, module)[0])
    return out
