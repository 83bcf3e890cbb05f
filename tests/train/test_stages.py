"""Every stage (the GG-CNN / GR-ConvNet baselines included) trains on the toy dataset in order
(module-scoped: compiled once), frozen trees stay put, optimizer state holds only trainable leaves,
kill-and-resume is bit-identical, bad configs fail clearly, baseline work dirs load for evaluation."""

import dataclasses
import json
import os

import numpy as np
import pytest

jax = pytest.importorskip("jax")

from flax import traverse_util  # noqa: E402

from tiny_experiment import tiny_dataset, train  # noqa: E402

from fsg_jax.data.episodes import EpisodeSampler  # noqa: E402
from fsg_jax.models.variables import module_variables  # noqa: E402
from fsg_jax.train import checkpoint as ckpt  # noqa: E402
from fsg_jax.train import partition  # noqa: E402
from fsg_jax.train.config import load_config  # noqa: E402
from fsg_jax.train.stages import get_stage, mark_frozen_trunk  # noqa: E402
from fsg_jax.train.trainer import build_models, init_variables  # noqa: E402

TINY = os.path.join(os.path.dirname(__file__), "tiny_experiment.py")
ORDER = ("backbone", "angle", "width", "fss", "quality", "joint", "ggcnn", "grconvnet")


def tiny(stage, *overrides):
    return load_config(f"{TINY}:{stage}", list(overrides))


def own(variables, module):
    """One module's {'params', 'batch_stats'} out of the variables layout {collection: {module: ...}}."""
    return module_variables(variables, module)


def _flat(tree):
    return {"/".join(p): np.asarray(v) for p, v in traverse_util.flatten_dict(tree).items()}


def assert_trees_equal(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        assert fa[k].dtype == fb[k].dtype and np.array_equal(fa[k], fb[k]), k


INITS = {"angle": ["backbone"], "width": ["backbone"], "quality": ["backbone", "fss"]}  # earlier stages loaded


def init_overrides(stage, workdirs):
    return [f"--config.init.{m}={workdirs[m]}" for m in INITS.get(stage, [])]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    w = {s: str(root / s) for s in ORDER}
    out = {}
    for s in ORDER:
        overrides = init_overrides(s, w)
        if s == "backbone":  # one step per epoch (4 frames, batch 4): every 3 epochs = every 3 steps
            overrides += ["--config.train.val_every=0", "--config.train.val_every_epochs=3"]
        out[s] = train(tiny(s, *overrides), w[s], progress=False)
    return w, out


def _losses(workdir):
    rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
    return [r["loss"] for r in rows if r["split"] == "train"]


# The fraction by which the last two steps' mean loss is at least below the first two's. The class-agnostic
# stages see the same 4 frames every step (one batch per epoch, no augmentation), so their drop is no batch
# noise; GG-CNN on 17 px views reaches its predict-the-mean floor within a few steps, hence its 1 %.
REAL_DROP = {"ggcnn": 0.01}


@pytest.mark.parametrize("stage", ORDER)
def test_loss_falls(runs, stage):
    w, _ = runs
    losses = _losses(w[stage])
    assert len(losses) == 6 and all(np.isfinite(losses))
    assert losses[-1] < losses[0], losses
    assert np.mean(losses[-2:]) < (1 - REAL_DROP.get(stage, 0.03)) * np.mean(losses[:2]), losses


def test_frozen_subtrees_bit_identical(runs):
    w, out = runs
    backbone = ckpt.load_module_variables(w["backbone"], "backbone")[0]
    for s in ("angle", "width", "quality"):
        assert_trees_equal(own(out[s]["vars"], "backbone"), backbone)
    fss = ckpt.load_module_variables(w["fss"], "fss")[0]
    assert_trees_equal(own(out["quality"]["vars"], "fss"), fss)
    # the fss stage froze the trunk (layer0.*) of a randomly initialised module: still the init values
    cfg = tiny("fss")
    init = init_variables(build_models(cfg, get_stage("fss")), cfg)
    trunk = {k: v for k, v in _flat(own(init, "fss")).items() if "layer0" in k}
    got = _flat(own(out["fss"]["vars"], "fss"))
    assert trunk and all(np.array_equal(got[k], v) for k, v in trunk.items())
    assert not np.array_equal(got["params/cls/kernel"], _flat(own(init, "fss"))["params/cls/kernel"])
    # the trained module did move
    assert not np.array_equal(out["angle"]["vars"]["params"]["angle"]["outc"]["conv"]["kernel"],
                              init_variables(build_models(tiny("angle"), get_stage("angle")),
                                             tiny("angle"))["params"]["angle"]["outc"]["conv"]["kernel"])


def test_optimizer_state_holds_no_frozen_leaves(runs):
    w, out = runs
    mngr = ckpt.manager(os.path.join(w["angle"], "ckpt"), None)
    r = ckpt.restore(mngr)
    mngr.close()
    sizes = sorted(int(np.size(v)) for v in r["opt_state"].values())
    angle_params = sum(int(np.size(v)) for v in jax.tree.leaves(out["angle"]["vars"]["params"]["angle"]))
    backbone_params = sum(int(np.size(v)) for v in jax.tree.leaves(out["angle"]["vars"]["params"]["backbone"]))
    # Adam: mu and nu per trainable leaf + scalar step counts; nothing of the frozen backbone
    assert 2 * angle_params <= sum(sizes) <= 2 * angle_params + 4 < 2 * angle_params + backbone_params


def test_best_checkpoint_and_layout(runs):
    w, _ = runs
    assert sorted(os.listdir(w["backbone"])) == [".lock", "best", "ckpt", "config.json", "metrics.jsonl",
                                                "tensorboard"]
    assert sorted(os.listdir(os.path.join(w["backbone"], "ckpt"))) == ["3", "6"]
    assert len(os.listdir(os.path.join(w["backbone"], "best"))) == 1
    rows = [json.loads(line) for line in open(os.path.join(w["backbone"], "metrics.jsonl"))]
    assert [r["step"] for r in rows if r["split"] == "val"] == [3, 6]
    summary = json.load(open(os.path.join(w["backbone"], "config.json")))["data_summary"]
    assert summary["train"]["steps_per_epoch"] == 1 and summary["val"]["every_steps"] == 3
    assert summary["val"]["episodes"] == 12  # val_steps 3 over a one-batch pass: its epochs 0, 1, 2


@pytest.mark.parametrize("stage", ["backbone", "grconvnet"])  # grconvnet: BatchNorm running stats resume too
def test_kill_and_resume_is_bit_identical(tmp_path, stage):
    cfg = tiny(stage)
    full = train(cfg, str(tmp_path / "full"), progress=False)
    part = train(cfg, str(tmp_path / "killed"), stop_after=4, progress=False)  # killed after step 4, ckpt at 3
    assert part["step"] == 4
    resumed = train(cfg, str(tmp_path / "killed"), progress=False)
    assert resumed["step"] == 6
    assert_trees_equal(full["vars"], resumed["vars"])
    m = [ckpt.manager(str(tmp_path / d / "ckpt"), None) for d in ("full", "killed")]
    a, b = (ckpt.restore(x) for x in m)
    for x in m:
        x.close()
    assert_trees_equal(a["opt_state"], b["opt_state"])
    assert _losses(str(tmp_path / "full")) == _losses(str(tmp_path / "killed"))


def test_signal_lock_resume_config_and_tensorboard(tmp_path, monkeypatch):
    """SIGTERM mid-run saves after the step and stops (exit status 143), the resumed run is bit-identical to
    an uninterrupted one; a held work dir and a resume with changed values are refused; TensorBoard events
    mirror metrics.jsonl."""
    import signal

    from test_run_guards import _events

    from fsg_jax.data.output_files import WorkdirBusy, hold_lock
    from fsg_jax.train import run_guards, trainer

    cfg, wd = tiny("backbone"), str(tmp_path / "stopped")
    full = train(cfg, str(tmp_path / "full"), progress=False)
    real = trainer.make_steps

    def make_steps(*args, **kwargs):
        train_step, eval_step = real(*args, **kwargs)
        calls = []

        def step(*a):
            calls.append(1)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGTERM)
            return train_step(*a)
        return step, eval_step

    monkeypatch.setattr(trainer, "make_steps", make_steps)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(run_guards.Stopped, match=r"stopped by SIGTERM after step 2: saved .*ckpt/2;") as stop:
        train(cfg, wd, progress=False)
    assert stop.value.exit_status == 143 and signal.getsignal(signal.SIGTERM) == before
    monkeypatch.undo()
    with hold_lock(wd, "another run"):
        with pytest.raises(WorkdirBusy, match=f"{wd} is in use by pid {os.getpid()} "):
            train(cfg, wd, progress=False)
    changed = tiny("backbone", "--config.optimizer.lr=0.5", "--config.data.workers=1")  # workers: host-only
    with pytest.raises(ValueError, match=r"other config values: optimizer.lr: 0.01 -> 0.5; give the recorded"):
        train(changed, wd, progress=False)
    resumed = train(cfg, wd, progress=False)
    assert resumed["step"] == 6
    assert_trees_equal(full["vars"], resumed["vars"])
    assert _losses(wd) == _losses(str(tmp_path / "full"))
    recorded = open(os.path.join(wd, "config.json")).read()
    train(changed, wd, progress=False, allow_changes=True)  # allowed: appended to the history
    assert open(os.path.join(wd, "config.json")).read() == recorded
    history = [json.loads(x) for x in open(os.path.join(wd, "config_history.jsonl"))]
    assert history == [{"resumed_at_step": 6, "time": history[0]["time"],
                        "changes": {"optimizer.lr": {"was": 0.01, "now": 0.5}}}]
    for w in (wd, str(tmp_path / "full")):
        tb = sorted((s, v) for t, s, v in _events(os.path.join(w, "tensorboard")) if t == "train/loss")
        assert [s for s, _ in tb] == list(range(1, 7))
        assert [v for _, v in tb] == pytest.approx(_losses(w), rel=1e-6)


def test_bad_configs_fail_clearly(runs, tmp_path):
    w, _ = runs
    with pytest.raises(ValueError, match="unknown stage 'nope'"):
        tiny("backbone", "--config.stage=nope")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        train(tiny("angle", f"--config.init.backbone={tmp_path / 'missing'}"), str(tmp_path / "a"), progress=False)
    with pytest.raises(ValueError, match="another model"):
        train(tiny("angle", f"--config.init.backbone={w['backbone']}", "--config.model.backbone.filters=[4, 4, 4, 4, 8]"),
              str(tmp_path / "b"), progress=False)
    with pytest.raises(ValueError, match="stage 'backbone', not 'angle'"):
        train(tiny("angle"), w["backbone"], progress=False)
    with pytest.raises(ValueError, match="no key"):
        tiny("backbone", "--config.train.nmu_steps=3")


def test_nan_stops_without_saving(tmp_path):
    cfg = tiny("backbone", "--config.optimizer.lr=float('nan')".replace("float('nan')", "1e39"))
    cfg.optimizer.lr = float("nan")
    with pytest.raises(FloatingPointError, match="last good checkpoint"):
        train(cfg, str(tmp_path / "nan"), progress=False)
    assert not os.listdir(tmp_path / "nan" / "ckpt")


def test_cli_train_and_plot(runs, tmp_path, tiny_datasets):
    from fsg_jax.cli import main

    w = str(tmp_path / "cli")
    assert main(["train", "--config", f"{TINY}:backbone", "--workdir", w, "--no-progress"]) == 0
    assert main(["plot", w]) == 0
    assert os.path.getsize(os.path.join(w, "curves.png")) > 1000
    assert main(["train", "--config", f"{TINY}:backbone", "--workdir", w, "--config.stage=nope"]) == 2
    with pytest.raises(SystemExit):
        main(["train", "--config", f"{TINY}:backbone", "--workdir", w, "--bogus"])


def test_fsgnet_variables_from_stage_workdirs(runs):
    w, out = runs
    v = ckpt.fsgnet_variables({"fss": w["fss"], "backbone": w["backbone"], "angle": w["angle"],
                               "width": w["width"], "quality": w["quality"]})
    assert sorted(v["params"]) == ["angle", "backbone", "fss", "quality", "width"]
    assert sorted(v["batch_stats"]) == ["angle", "backbone", "quality", "width"]  # prototype_fss has no BN
    assert_trees_equal(v["params"]["angle"], out["angle"]["vars"]["params"]["angle"])


def test_checkpoints_of_the_older_layout_still_load(runs, tmp_path):
    """Work dirs written before the variables layout was unified ({module: {collection: ...}}) restore in
    the one layout, for later stages' init paths and for the evaluation alike."""
    from fsg_jax.eval.checkpoints import load_modules
    from fsg_jax.models import variables as variables_layout

    w, out = runs
    new = out["angle"]["vars"]
    old = {m: variables_layout.module_variables(new, m) for m in variables_layout.modules_of(new)}
    assert sorted(old) == ["angle", "backbone"] and set(old["angle"]) == {"params", "batch_stats"}
    mngr = ckpt.manager(str(tmp_path / "old" / "best"), 1, items=("params", "meta"))
    ckpt.save(mngr, 6, old, {"step": 6, "stage": "angle", "model": {}})
    mngr.close()
    assert_trees_equal(ckpt.load_module_variables(str(tmp_path / "old"), "angle")[0], own(new, "angle"))
    _, variables, _ = load_modules([str(tmp_path / "old")], ["angle", "backbone"])
    assert_trees_equal(variables, new)


def test_baseline_workdirs_load_for_evaluation(runs):
    """What `fsg-jax tables` does for the ggcnn_fss / grconvnet_fss rows: modules rebuilt from the work dirs'
    meta, the baseline's pos map restricted to the few-shot mask, angle / width decoded from its maps."""
    from fsg_jax.eval.checkpoints import load_modules
    from fsg_jax.eval.runners import make_runner

    w, out = runs
    cfg = tiny("fss")
    spec = dataclasses.replace(get_stage("fss").episode_spec(cfg, "train", True), grasp_maps=True)  # with depth
    batch = EpisodeSampler(tiny_dataset(cfg), spec).batch(0, 0)  # tiny: no augmentation
    for name in ("ggcnn", "grconvnet"):
        models, variables, meta = load_modules([w["fss"], w[name]], ["fss", name])
        assert meta["stage"] == name and type(models[name]).__name__ == {"ggcnn": "GGCNN", "grconvnet": "GRConvNet"}[name]
        assert_trees_equal(own(variables, name), own(out[name]["vars"], name))
        maps = make_runner(f"{name}_fss", models, variables)(batch)
        assert maps["score"].shape == maps["fss_mask"].shape == batch["fss_label"].shape
        assert np.all(np.abs(maps["angle_rad"]) <= np.pi / 2 + 1e-6) and np.isfinite(maps["width_mm"]).all()
        for score, mask in zip(maps["score"], maps["fss_mask"]):  # outside a non-empty mask: -inf
            assert not mask.any() or np.all(np.isneginf(score[~mask])) and np.isfinite(score[mask]).all()
TINY_ASGNET = ("--config.model.fss_name=asgnet", "--config.data.image_size=57", "--config.train.num_steps=2",
               "--config.train.ckpt_every=2",
               "--config.model.fss={'layers': [1, 1, 1, 1], 'width': 8, 'stem_width': 8, 'reduce_dim': 16, "
               "'build_layer4': False}")


@pytest.mark.parametrize("freeze_trunk", [True, False])
def test_fss_trunk_batchnorm(tmp_path, freeze_trunk):
    # A frozen ASGNet trunk runs on its running averages inside the train step (mark_frozen_trunk) and
    # keeps its batch_stats bit-identical; a trainable trunk updates them with batch statistics.
    frozen = "['^fss/layer[0-4][./]']" if freeze_trunk else "[]"
    cfg = tiny("fss", *TINY_ASGNET, f"--config.train.frozen={frozen}")
    models = build_models(cfg, get_stage("fss"))
    init = init_variables(models, cfg)
    mask = partition.frozen_mask(init, cfg.train.frozen)
    assert mark_frozen_trunk(models, mask)["fss"].frozen_trunk is freeze_trunk
    out = train(cfg, str(tmp_path / "w"), progress=False)
    before, after = _flat(init["batch_stats"]["fss"]), _flat(out["vars"]["batch_stats"]["fss"])
    trunk = [k for k in before if k.startswith("layer")]
    assert trunk and before.keys() == after.keys()
    unchanged = [np.array_equal(before[k], after[k]) for k in trunk]
    assert all(unchanged) if freeze_trunk else not any(unchanged)
    head = _flat(init["params"]["fss"])["cls.3/kernel"]
    assert not np.array_equal(head, _flat(out["vars"]["params"]["fss"])["cls.3/kernel"])


def test_best_checkpoint_follows_best_metric(tmp_path):
    # fss keeps its best val IoU (upstream ASGNet / PFENet model selection), other stages their lowest loss
    cfg = tiny("fss", "--config.train.val_every=1", "--config.train.val_steps=1",
               "--config.toy.frames={'train': 4, 'test_seen': 12}", "--config.train.frozen=[]",
               "--config.train.num_steps=10", "--config.optimizer.lr=0.5")  # val loss rises while IoU peaks
    assert cfg.train.best_metric == "iou" and tiny("backbone").train.best_metric == "loss"
    train(cfg, str(tmp_path / "iou"), progress=False)
    rows = [json.loads(line) for line in open(tmp_path / "iou" / "metrics.jsonl")]
    val = [r for r in rows if r["split"] == "val"]
    best = max(val, key=lambda r: (r["iou"], -r["step"]))  # the first step reaching the maximum
    mngr = ckpt.manager(str(tmp_path / "iou" / "best"), None, items=("params", "meta"))
    assert mngr.latest_step() == best["step"]
    mngr.close()
    cfg.train.best_metric = "loss"
    lowest = min(val, key=lambda r: (r["loss"], r["step"]))
    assert lowest["step"] != best["step"]  # the two rules pick different checkpoints here
    train(cfg, str(tmp_path / "loss"), progress=False)
    mngr = ckpt.manager(str(tmp_path / "loss" / "best"), None, items=("params", "meta"))
    assert mngr.latest_step() == lowest["step"]
    mngr.close()
    cfg.train.best_metric = "nope"
    with pytest.raises(ValueError, match="best_metric 'nope' is not a validation metric"):
        train(cfg, str(tmp_path / "bad"), progress=False)



def test_fss_validates_letterboxed_episodes_every_epoch(tmp_path):
    """The paper few-shot protocol end to end at toy size: the letterbox view, every 2 epochs of 2 steps."""
    cfg = tiny("fss", "--config.data.val_view=letterbox", "--config.train.val_every=0",
               "--config.train.val_every_epochs=2", "--config.toy.frames={'train': 8, 'test_seen': 8}")
    train(cfg, str(tmp_path / "w"), progress=False)
    rows = [json.loads(line) for line in open(tmp_path / "w" / "metrics.jsonl")]
    assert [r["step"] for r in rows if r["split"] == "val"] == [4, 6]  # epochs 2 and the last step
    summary = json.load(open(tmp_path / "w" / "config.json"))["data_summary"]
    assert summary["train"]["steps_per_epoch"] == 2 and summary["val"]["every_steps"] == 4


# |loss_bf16 - loss_f32| / |loss_f32| at each of the first 3 steps: bfloat16 rounds each op's result to 8
# mantissa bits (relative 2^-9); measured at most 1.6e-2 over the tiny stages, growing with the updates
BF16_REL_LOSS = 0.05
# a stage per kind of step (within the CI budget): the Backbone trained alone, the few-shot fine-tune, Quality on
# the frozen few-shot module and Backbone, GR-ConvNet (transposed convolutions, residual blocks); Angle / Width /
# Joint train the same UNets with the bins CE on a frozen Backbone, GG-CNN the same layer kinds without BatchNorm
BF16_STAGES = ("backbone", "fss", "quality", "grconvnet")


@pytest.mark.parametrize("stage", BF16_STAGES)
def test_bfloat16_steps_track_float32_and_state_stays_float32(runs, tmp_path, stage):
    """`train.compute_dtype=bfloat16`: 3 trainer steps from the same variables and batches as the float32 run
    of `runs`; parameters, optimizer state, BatchNorm statistics and the loss stay float32."""
    w, f32_out = runs
    config = tiny(stage, *init_overrides(stage, w), "--config.train.compute_dtype=bfloat16")
    out = train(config, tmp_path / stage, progress=False, stop_after=3)
    f32, bf16 = np.array(_losses(w[stage])[:3]), np.array(_losses(tmp_path / stage))
    rel = np.abs(bf16 - f32) / np.abs(f32)
    assert len(bf16) == 3 and np.all(rel < BF16_REL_LOSS), (f32, bf16, rel)
    assert np.any(bf16 != f32)  # bfloat16 compute is in effect
    r = ckpt.restore(str(tmp_path / stage / "ckpt"))  # the step's state as the trainer saved it at step 3
    floats = {k: np.asarray(v).dtype for k, v in {**_flat(out["vars"]), **r["opt_state"]}.items()
              if np.issubdtype(np.asarray(v).dtype, np.floating)}
    assert set(floats.values()) == {np.dtype(np.float32)}, floats
    assert _flat(out["vars"]).keys() == _flat(f32_out[stage]["vars"]).keys()  # BatchNorm statistics included
