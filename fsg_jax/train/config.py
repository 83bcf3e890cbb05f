"""Experiment configs: `load_config('experiments/file.py:arg', overrides)`, `parse_arg` and `validate_config`.

An experiment file is a complete `get_config(arg)` returning an `ml_collections.ConfigDict` (big_vision's
manner): the paper setting first, then a short ``if arg.quick:`` block. Keys (all overridable with
``--config.key=value``; a bad key, type or range is one error naming the key, before anything is built):

  stage                          fss | backbone | angle | width | quality | joint | ggcnn | grconvnet
  seed                           data order, augmentation, init and dropout all derive from it
  data.path                      offline dataset folder (`fsg-jax convert --out`)
  data.train_split / val_split   'train' / 'test_seen' (GraspNet's splits)
  data.image_size / crop_size    model input side / query crop side before the resize (None = min(H, W))
  data.shots, data.max_sp        5 supports, 5 ASGNet seeds per support
  data.folds, data.fold          few-shot folds (Table I by default) and the held-out fold of the fss stage
  data.classes / exclude_classes extra class rules on top of the stage's (None / [])
  data.quality_classes           quality / joint targets: 'paper' (every class but folds 0-2) | 'upstream' (the 7
                                 classes upstream's train_cls.npy selects, `episodes.UPSTREAM_QUALITY_CLASSES`) | 'all'
  data.min_support_frames        None = `shots` distinct frames; smaller allows repeats on tiny datasets
  data.train_scenes              None = every scene of train_split; a list = only those scenes' frames (the
                                 demo trains the few-shot module and the Quality module on disjoint scenes)
  data.frame_list / val_frame_list  an upstream-format list (`lists/train_split.txt`: 'scene_XXXX/<camera>/rgb/
                                 NNNN.png ...' a line) of the training / validation frames; None = no list
  data.train_views_per_scene / val_views_per_scene  without a list: a fixed subset of this many frames per
                                 scene (the paper configs: upstream's list sizes), None = every frame
  data.augment, depth_span_mm    training augmentation on/off, depth translation span
  data.val_view                  the validation view: 'crop' (the target-holding crop_size square) |
                                 'letterbox' (ASGNet's: the whole frame letterboxed to crop_size, label 255 in
                                 the padding; the paper few-shot configs)
  data.query_scale_rotate        ASGNet's scale 0.8-1.25 / rotation +-10 deg of the training query (the paper
                                 few-shot configs; the supports always get it)
  data.workers, data.prefetch    loader workers and batches in flight
  data.worker_kind               'thread' (one process, `workers` threads per batch) | 'process' (`workers`
                                 spawned processes, each making whole batches; docs/performance.md)
  model.fss_name                 asgnet | pfenet | scl | prototype_fss
  model.<module>                 overrides of `fsg_jax.models.build(module, **overrides)`
  optimizer.name/lr/weight_decay/momentum/schedule/power/decoupled, optimizer.clip_norm (global; None = none)
  optimizer.head_lr_mult         lr multiplier of every trainable leaf outside the few-shot trunk (ASGNet's
                                 x10 on the new layers; 1 elsewhere)
  loss.aux_weight, loss.angle_weights, loss.background_bins, loss.fss_fg_weight,
  loss.quality_pos_weight        (None = upstream's unweighted losses)
  loss.width_bin_weights         width CE class weights: 'paper' (unweighted) | 'upstream' (upstream's 16-weight
                                 vector, `losses.UPSTREAM_WIDTH_WEIGHTS_16`, its first model.width.num_classes) |
                                 a list of num_classes weights
  loss.quality_loss              'smooth_l1' (the paper's) | 'ce' (the paper's alternative: sigmoid binary CE
                                 against the soft target)
  train.num_steps, batch_size, log_every, ckpt_every, max_to_keep
  train.val_every                validate every N steps (0 = never), and after the last step
  train.val_every_epochs         None = train.val_every steps; N = every N x the epoch's steps (upstream's and
                                 ASGNet's unit: 1 in the paper configs), and val_every is unused
  train.val_steps                validation batches of train.batch_size episodes, the validation sampler's
                                 epochs 0, 1, ... in turn (ASGNet repeats its loader up to its 2,000 episodes);
                                 None = one whole pass (the whole validation list)
  train.num_epochs               None = train.num_steps steps; N = N x the epoch's steps (its episodes // batch
                                 size), upstream's unit, and num_steps is unused
  train.frozen                   regexes over leaf names 'module/path/to/leaf': the frozen variables (running
                                 averages, no gradient, no optimizer state); every other leaf trains.
                                 '^backbone/' freezes a module, '^fss/layer[0-4][./]' the few-shot trunk
  train.data_parallel            shard the batch over the local devices
  train.best_metric              validation metric of the best/ checkpoint (what `init` loads): 'miou' (max, the
                                 mean over the fold's classes of each class's IoU, upstream ASGNet / PFENet's
                                 and the FSS literature's criterion) or 'iou' (pooled foreground IoU) for fss;
                                 'loss' (min) otherwise
  train.fast_compile             XLA -O0 for the steps (compiles faster, runs slower: tests / tiny runs)
  train.compute_dtype            'float32' | 'bfloat16': the dtype the modules compute in (their `dtype` field);
                                 parameters, optimizer state, BatchNorm statistics and the loss stay float32.
                                 'bfloat16' is for GPUs / TPUs (docs/performance.md); a CPU gains nothing
  init.<module>                  an earlier stage's work dir (or an import-weights dir) to load that module from
  init.allow_random              True lets a stage start a module that must come pretrained from random weights
                                 (`check_pretrained`; the :quick configs set it: their modules are small and new)
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import importlib.util
import math
import os
import re

import ml_collections

from fsg_jax.data.augment import VIEWS
from fsg_jax.data.episodes import QUALITY_CLASS_RULES
from fsg_jax.data.loader import WORKER_KINDS
from fsg_jax.models import FEW_SHOT_NAMES, MODULES, module_class
from fsg_jax.train.losses import QUALITY_LOSSES, WIDTH_BIN_WEIGHTS, bin_class_weights
from fsg_jax.train.partition import frozen_modules
from fsg_jax.train.stages import get_stage

# The repository's experiments/ folder (configs are files of the source tree, not of the package).
EXPERIMENTS_DIR = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", "..", "experiments"))


def experiment_path(name: str) -> str:
    """'table2.py:quick' -> the same spec with the file in the repository's experiments/ folder."""
    return os.path.join(EXPERIMENTS_DIR, name)


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
    """A config file's argument: 'quick,fold=2' -> {quick: True, fold: 2, ...} over `defaults`.

    A bare word sets a bool default to True; ``key=value`` is converted to the default's type. Keys that
    are not in `defaults` are an error listing the ones that are."""
    out = ml_collections.ConfigDict(defaults)
    for part in filter(None, (p.strip() for p in (arg or "").split(","))):
        key, eq, text = (s.strip() for s in part.partition("="))
        if key not in defaults:
            raise ValueError(f"unknown argument(s) [{key!r}]; it takes {', '.join(defaults) or 'none'}")
        default = defaults[key]
        if isinstance(default, bool):
            if eq and text not in ("True", "False"):
                raise ValueError(f"argument {key} is a flag (`{key}`), got {part!r}")
            out[key] = not eq or text == "True"
        elif not eq:
            raise ValueError(f"argument {key} needs a value ({key}=...)")
        elif isinstance(default, int):
            try:
                out[key] = int(text)
            except ValueError:
                raise ValueError(f"argument {key} must be an integer, got {text!r}") from None
        else:
            out[key] = text
    return out


# ---- overrides ----------------------------------------------------------------------------------------


def _parse_value(text: str, current):
    """The override text as the field's value: strings stay text, others are Python literals."""
    if isinstance(current, str):
        return text
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def _open_key(parts: list[str]) -> bool:
    """Keys that may be added by an override: init.<module> and model.<module>.<field>."""
    return (len(parts) == 2 and parts[0] == "init") or (len(parts) == 3 and parts[0] == "model")


def _no_key(key: str, name: str, node) -> ValueError:
    near = difflib.get_close_matches(name, [str(k) for k in node.keys()], n=1)
    hint = f"; did you mean {near[0]!r}?" if near else f" (known: {', '.join(sorted(map(str, node.keys())))})"
    return ValueError(f"--config.{key}: no key {name!r}{hint}")


def apply_override(config: ml_collections.ConfigDict, key: str, text: str) -> None:
    """``config.<key> = text`` parsed as the field's type, through ConfigDict's own type check."""
    parts = key.split(".")
    node = config
    for p in parts[:-1]:
        if not isinstance(node, ml_collections.ConfigDict):
            raise ValueError(f"--config.{key}: {p!r} is inside a {type(node).__name__}, not a config section")
        if p not in node:
            raise _no_key(key, p, node)
        node = node[p]
    leaf = parts[-1]
    if not isinstance(node, ml_collections.ConfigDict):
        raise ValueError(f"--config.{key}: the parent of {leaf!r} is a {type(node).__name__}, not a config section")
    if leaf not in node and not _open_key(parts):
        raise _no_key(key, leaf, node)
    current = node[leaf] if leaf in node else None
    value = _parse_value(text, current)
    try:
        node[leaf] = value
    except TypeError:
        raise ValueError(f"--config.{key}={text}: expected {type(current).__name__} (like {current!r}), "
                         f"got {type(value).__name__}") from None


# ---- validation ---------------------------------------------------------------------------------------

_INT, _NUM, _BOOL, _STR, _LIST, _NONE = "int", "number", "bool", "str", "list", "None"


def _is(value, kind: str) -> bool:
    if kind == _NONE:
        return value is None
    if kind == _BOOL:
        return isinstance(value, bool)
    if kind == _INT:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == _NUM:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind == _STR:
        return isinstance(value, str)
    return isinstance(value, (list, tuple))


def _at_least(lo):
    return (lambda v: v is None or not v < lo), f">= {lo}"  # NaN passes: the trainer's NaN guard reports it


def _one_of(*choices):
    return (lambda v: v in choices), "one of " + ", ".join(map(repr, choices))


# key -> (allowed types, optional (check, what it says)); every key must be present.
RULES: dict[str, tuple] = {
    "stage": ((_STR,),), "seed": ((_INT,),),
    "data.path": ((_STR,),), "data.train_split": ((_STR,),), "data.val_split": ((_STR,),),
    "data.image_size": ((_INT,), _at_least(1)), "data.crop_size": ((_INT, _NONE), _at_least(1)),
    "data.shots": ((_INT,), _at_least(1)), "data.max_sp": ((_INT,), _at_least(1)),
    "data.folds": ((_LIST,),), "data.fold": ((_INT,),),
    "data.classes": ((_LIST, _NONE),), "data.exclude_classes": ((_LIST,),),
    "data.quality_classes": ((_STR,), _one_of(*QUALITY_CLASS_RULES)),
    "data.min_support_frames": ((_INT, _NONE), _at_least(1)), "data.train_scenes": ((_LIST, _NONE),),
    "data.frame_list": ((_STR, _NONE),), "data.val_frame_list": ((_STR, _NONE),),
    "data.train_views_per_scene": ((_INT, _NONE), _at_least(1)), "data.val_views_per_scene": ((_INT, _NONE), _at_least(1)),
    "data.augment": ((_BOOL,),), "data.depth_span_mm": ((_NUM,), _at_least(0)),
    "data.workers": ((_INT,), _at_least(0)), "data.prefetch": ((_INT,), _at_least(0)),
    "data.worker_kind": ((_STR,), _one_of(*WORKER_KINDS)),
    "model.fss_name": ((_STR,), _one_of(*FEW_SHOT_NAMES)),
    "optimizer.name": ((_STR,), _one_of("adam", "sgd")), "optimizer.lr": ((_NUM,), _at_least(0)),
    "optimizer.weight_decay": ((_NUM,), _at_least(0)), "optimizer.momentum": ((_NUM,), _at_least(0)),
    "optimizer.schedule": ((_STR,), _one_of("constant", "poly")), "optimizer.power": ((_NUM,),),
    "optimizer.decoupled": ((_BOOL,),),
    "optimizer.clip_norm": ((_NUM, _NONE), (lambda v: v is None or v > 0, "> 0 or None")),
    "loss.aux_weight": ((_NUM,), _at_least(0)), "loss.angle_weights": ((_LIST, _NONE),),
    "loss.width_bin_weights": ((_STR, _LIST), (lambda v: not isinstance(v, str) or v in WIDTH_BIN_WEIGHTS,
                                               "one of " + ", ".join(map(repr, WIDTH_BIN_WEIGHTS)) + " or a list")),
    "loss.background_bins": ((_BOOL,),),
    "loss.fss_fg_weight": ((_NUM, _NONE), _at_least(0)), "loss.quality_pos_weight": ((_NUM, _NONE), _at_least(0)),
    "train.num_steps": ((_INT,), _at_least(0)), "train.batch_size": ((_INT,), _at_least(1)),
    "train.log_every": ((_INT,), _at_least(1)),
    "train.val_every": ((_INT,), _at_least(0)), "train.val_every_epochs": ((_INT, _NONE), _at_least(1)),
    "train.val_steps": ((_INT, _NONE), _at_least(1)), "train.ckpt_every": ((_INT,), _at_least(1)),
    "train.max_to_keep": ((_INT,), _at_least(1)), "train.frozen": ((_LIST,),),
    "train.data_parallel": ((_BOOL,),), "train.best_metric": ((_STR,),), "train.fast_compile": ((_BOOL,),),
    "train.compute_dtype": ((_STR,), _one_of("float32", "bfloat16")),
    "optimizer.head_lr_mult": ((_NUM,), (lambda v: v > 0, "> 0")),
    "loss.quality_loss": ((_STR,), _one_of(*QUALITY_LOSSES)),
    "train.num_epochs": ((_INT, _NONE), _at_least(1)),
    "init.allow_random": ((_BOOL,),),
    "data.query_scale_rotate": ((_BOOL,),),
    "data.val_view": ((_STR,), _one_of(*VIEWS)),
}


def _get(config, key: str):
    node = config
    for p in key.split("."):
        if not isinstance(node, (dict, ml_collections.ConfigDict)) or p not in node:
            raise ValueError(f"config.{key} is missing (every key: fsg_jax/train/config.py)")
        node = node[p]
    return node


def _check(key: str, value, kinds, check) -> None:
    if not any(_is(value, k) for k in kinds):
        raise ValueError(f"config.{key} must be {' or '.join(kinds)}, got {type(value).__name__} {value!r}")
    if check and not check[0][0](value):
        raise ValueError(f"config.{key} must be {check[0][1]}, got {value!r}")
    if isinstance(value, float) and math.isinf(value):
        raise ValueError(f"config.{key} must be finite, got {value!r}")


def validate_config(config) -> None:
    """Every training key's type and range, the stage, the fold and the module sections, before anything
    is built; the first problem is a ValueError naming its key."""
    for key, (kinds, *check) in RULES.items():
        _check(key, _get(config, key), kinds, check)
    if config.train.num_epochs is None and config.train.num_steps < 1:
        raise ValueError(f"config.train.num_steps must be >= 1, got {config.train.num_steps} (train.num_epochs "
                         "is None)")
    stage = get_stage(config.stage)
    for pattern in config.train.frozen:
        try:
            re.compile(pattern)
        except (re.error, TypeError) as err:
            raise ValueError(f"config.train.frozen: {pattern!r} is not a regex ({err})") from None
    folds = config.data.folds
    if not all(_is(f, _LIST) and all(_is(c, _INT) for c in f) for f in folds):
        raise ValueError(f"config.data.folds must be a list of lists of class ids, got {folds!r}")
    if not 0 <= config.data.fold < len(folds):
        raise ValueError(f"config.data.fold must be in 0..{len(folds) - 1}, got {config.data.fold}")
    for section in ("model", "init"):
        names = [k for k in config[section].keys() if k not in ("fss_name", "allow_random")]
        unknown = sorted(set(names) - set(MODULES))
        if unknown:
            raise ValueError(f"config.{section}: unknown module(s) {unknown}; modules: {', '.join(MODULES)}")
    for name in (k for k in config.model.keys() if k != "fss_name"):
        cls = module_class(config.model.fss_name if name == "fss" else name)
        fields = {f.name for f in dataclasses.fields(cls)} - {"parent", "name"}
        extra = sorted(set(config.model[name].keys()) - fields)
        if extra:
            raise ValueError(f"config.model.{name}: {cls.__name__} has no field(s) {extra}")
        if "dtype" in config.model[name]:  # one home: the trainer builds every module with train.compute_dtype
            raise ValueError(f"config.model.{name}.dtype: set config.train.compute_dtype instead")
    for name, path in config.init.items():
        if name != "allow_random" and not _is(path, _STR):
            raise ValueError(f"config.init.{name} must be a work dir (str), got {path!r}")
        if name != "allow_random" and name not in stage.modules:
            raise ValueError(f"config.init.{name}: stage {stage.name!r} has no module {name!r} ({stage.modules})")
    missing = sorted(set(stage.modules) - set(config.model.keys()))
    if missing:
        raise ValueError(f"config.model has no section for module(s) {missing} of stage {stage.name!r}")
    if "width" in stage.modules:
        _check_width_head(dict(config.model.width), config.loss.width_bin_weights, stage.name)


def _check_width_head(overrides: dict, weights, stage: str) -> None:
    """A trained Width head is in mm (the targets are 10 mm bins; 'px' is upstream's released layout, for
    evaluation) and `loss.width_bin_weights` fits its bins."""
    head = {**{f.name: f.default for f in dataclasses.fields(module_class("width"))}, **overrides}
    if head["unit"] != "mm":
        raise ValueError(f"config.model.width.unit must be 'mm' to train stage {stage!r} (the targets are 10 mm "
                         f"bins), got {head['unit']!r}")
    try:
        bin_class_weights(weights, head["num_classes"], WIDTH_BIN_WEIGHTS)
    except ValueError as err:
        raise ValueError(f"config.loss.width_bin_weights: {err} (model.width.num_classes = "
                         f"{head['num_classes']})") from None


# ---- pretrained modules -------------------------------------------------------------------------------

_FSS_RELEASES = {"asgnet": "s2_5s_resnet50.pth"}  # the COCO 5-shot release file FSG-Net started from


def _make_command(config, module: str, stage: str) -> str:
    """The command that makes `module`'s weights for `stage`."""
    fss_name = config.model.fss_name
    if module == "fss" and stage == "fss":
        return (f"`fsg-jax import-weights --name {fss_name} --pth {_FSS_RELEASES.get(fss_name, 'COCO_5SHOT.pth')} "
                f"--out weights/{fss_name}_coco_5shot` (COCO), or `fsg-jax import-weights --name {fss_name} "
                f"--trunk-only --pth resnet50_v2.pth --out weights/{fss_name}_trunk` (ImageNet trunk)")
    if module == "fss":
        fold = config.data.fold
        return (f"`fsg-jax train --config experiments/fss_{fss_name}.py:fold={fold} "
                f"--workdir runs/fss_fold{fold}`")
    return f"`fsg-jax train --config experiments/{module}.py --workdir runs/{module}`"


def missing_pretrained(config) -> list[tuple[str, str, str]]:
    """[(module, why, command)] of the stage's modules that must come pretrained but would start random.

    Those are the frozen modules (the Backbone under Angle / Width, the few-shot module and the Backbone
    under Quality, ...) and the few-shot module wherever it is trained, whose trunk upstream starts from
    COCO / ImageNet weights. Modules upstream trains from scratch (the Backbone stage's) are not listed."""
    stage = get_stage(config.stage)
    frozen = frozen_modules(stage.modules, config.train.frozen)
    out = []
    for m in (m for m in stage.modules if m in frozen or m == "fss"):
        path = config.init[m] if m in config.init else ""
        if not path:
            why = "is not set"
        elif not os.path.exists(path):
            why = f"= {path!r} does not exist"
        else:
            continue
        out.append((m, why, _make_command(config, m, stage.name)))
    return out


def check_pretrained(config, workdir: str | None = None) -> None:
    """ValueError naming every `config.init.<module>` a stage lacks (`missing_pretrained`) and the command
    that makes it, unless ``config.init.allow_random`` or `workdir` already holds a checkpoint to resume.
    Runs before anything is compiled."""
    if config.init.allow_random:
        return
    ckpt_dir = os.path.join(workdir, "ckpt") if workdir else None
    if ckpt_dir and os.path.isdir(ckpt_dir) and os.listdir(ckpt_dir):
        return  # a resume: the init paths are not read
    missing = missing_pretrained(config)
    if missing:
        what = {m: "the few-shot trunk" if m == "fss" and config.stage == "fss" else f"the frozen {m}"
                for m, _, _ in missing}
        parts = [f"config.init.{m} {why} ({what[m]} would start from random weights): make it with {cmd}"
                 for m, why, cmd in missing]
        raise ValueError(f"stage {config.stage!r}: " + "; ".join(parts)
                         + "; --config.init.allow_random=True trains from random weights anyway")


# ---- loading ------------------------------------------------------------------------------------------


def load_config(spec: str, overrides: list[str] = (), *, what: str = "experiment config",
                check_stage: bool = True) -> ml_collections.ConfigDict:
    """`path/to/file.py[:arg]` -> the file's get_config(arg), then `--config.key=value` overrides.

    With `check_stage` (training configs) the whole config is validated (`validate_config`) before anything
    is built. Errors (FileNotFoundError / ValueError) name the file, the argument or the key."""
    path, _, arg = spec.partition(":")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} ({what}) does not exist")
    mod_spec = importlib.util.spec_from_file_location(f"_fsg_config_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    if not callable(getattr(module, "get_config", None)):
        raise ValueError(f"{path} ({what}) has no get_config(arg)")
    try:
        config = module.get_config(arg or None)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    if not isinstance(config, ml_collections.ConfigDict):
        config = ml_collections.ConfigDict(config)
    for item in overrides:
        if not item.startswith("--config.") or "=" not in item:
            raise ValueError(f"override {item!r} must look like --config.key=value")
        key, _, text = item[len("--config."):].partition("=")
        apply_override(config, key, text)
    if check_stage:
        validate_config(config)
    return config
