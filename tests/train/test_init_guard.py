"""A paper-size stage never starts a module that must come pretrained from random weights: `fsg-jax train`
exits 2 before anything is compiled, naming each missing `config.init.<module>` and the command that makes
it; the Backbone stage, `--config.init.allow_random=True`, existing init dirs, a resume and the :quick
configs pass. Also: the ASGNet recipe's x10 lr on the layers outside the few-shot trunk, and the class
mIoU of the few-shot validation."""

import os

import jax
import numpy as np
import pytest

from fsg_jax.cli import main
from fsg_jax.train import trainer
from fsg_jax.train.config import check_pretrained, experiment_path, load_config


class ReachedData(Exception):
    pass


@pytest.fixture
def train_cli(tmp_path, monkeypatch, capsys):
    """`fsg-jax train` of a paper config -> (status, stderr); compiling or opening data is an error."""
    def no_compile(*args, **kwargs):
        raise AssertionError("something was compiled")

    def reached_data(*args, **kwargs):
        raise ReachedData

    monkeypatch.setattr(trainer, "init_variables", no_compile)
    monkeypatch.setattr(trainer, "make_steps", no_compile)
    monkeypatch.setattr(trainer, "open_dataset", reached_data)

    def run(file, *overrides, workdir=None):
        workdir = workdir or tmp_path / "w"
        status = main(["train", "--config", experiment_path(file), "--workdir", str(workdir), "--no-progress",
                       "--config.data.path=/nonexistent", *overrides])
        return status, capsys.readouterr().err

    return run


@pytest.mark.parametrize("file, missing, commands", [
    # (the paper configs' default init dirs runs/<stage> are pointed at a missing folder; fss stages have none)
    ("angle.py", ["backbone"], ["fsg-jax train --config experiments/backbone.py --workdir runs/backbone"]),
    ("width.py", ["backbone"], ["fsg-jax train --config experiments/backbone.py --workdir runs/backbone"]),
    ("quality.py", ["fss", "backbone"], ["fsg-jax train --config experiments/fss_asgnet.py:fold=3 --workdir "
                                         "runs/fss_fold3", "fsg-jax train --config experiments/backbone.py"]),
    ("fss_asgnet.py", ["fss"], ["fsg-jax import-weights --name asgnet --pth s2_5s_resnet50.pth",
                                "fsg-jax import-weights --name asgnet --trunk-only --pth resnet50_v2.pth"]),
    ("fss_pfenet.py", ["fss"], ["fsg-jax import-weights --name pfenet"]),
    ("joint.py", ["fss"], ["fsg-jax train --config experiments/fss_asgnet.py:fold=3"]),
])
def test_a_random_pretrained_module_exits_2_before_compiling(train_cli, tmp_path, file, missing, commands):
    defaults = load_config(experiment_path(file)).init
    status, err = train_cli(file, *(f"--config.init.{m}={tmp_path / 'nope'}" for m in missing if m in defaults))
    assert status == 2 and err.startswith("fsg-jax train: error: ") and err.count("\n") == 1, err
    for m in missing:
        assert f"config.init.{m} " in err, err
    for other in {"fss", "backbone", "angle", "width", "quality"} - set(missing):
        assert f"config.init.{other} " not in err, err
    for cmd in commands:
        assert cmd in err, err
    assert "--config.init.allow_random=True" in err
    assert not (tmp_path / "w").exists()  # nothing written


def test_the_backbone_stage_the_opt_out_existing_inits_and_a_resume_pass(train_cli, tmp_path):
    with pytest.raises(ReachedData):  # trained from scratch upstream: nothing to import
        train_cli("backbone.py")
    with pytest.raises(ReachedData):
        train_cli("quality.py", "--config.init.allow_random=True")
    made = tmp_path / "made"
    made.mkdir()
    with pytest.raises(ReachedData):
        train_cli("quality.py", f"--config.init.fss={made}", f"--config.init.backbone={made}")
    resume = tmp_path / "resume"
    os.makedirs(resume / "ckpt" / "2")
    with pytest.raises(ReachedData):
        train_cli("angle.py", "--config.init.backbone=", workdir=resume)
    status, err = train_cli("angle.py", "--config.init.allow_random=maybe")
    assert status == 2 and "--config.init.allow_random=maybe: expected bool" in err


@pytest.mark.parametrize("spec", ["fss_asgnet.py:quick", "fss_pfenet.py:quick", "fss_scl.py:quick", "angle.py:quick",
                                  "width.py:quick", "quality.py:quick", "joint.py:quick", "backbone.py:quick"])
def test_quick_configs_opt_out(spec):
    config = load_config(experiment_path(spec))
    for k in [k for k in config.init if k != "allow_random"]:
        config.init[k] = "/nonexistent"
    check_pretrained(config)  # no error: they set init.allow_random (the Backbone stage needs nothing)
    assert config.init.get("allow_random") or config.stage == "backbone"


def test_head_lr_mult_scales_every_leaf_outside_the_fss_trunk():
    """SGD (momentum 0.9, coupled wd) with lr 0.005 and head_lr_mult 10: the first update of a trunk leaf is
    -lr (g + wd p), of any other leaf -10 lr (g + wd p), by hand."""
    oc = load_config(experiment_path("fss_asgnet.py")).optimizer
    assert oc.lr == 0.005 and oc.head_lr_mult == 10.0
    tx = trainer.make_optimizer(oc, total_steps=100)
    params = {"fss": {"layer0.0": {"kernel": np.ones(2)}, "layer3": {"0": {"conv1": {"kernel": np.ones(2)}}},
                      "down_conv.0": {"kernel": np.ones(2)}, "fem": {"cls.3": {"bias": np.ones(2)}}},
              "quality": {"inc": {"kernel": np.ones(2)}}}
    grads = jax.tree.map(lambda x: np.full_like(x, 2.0), params)
    updates, _ = tx.update(grads, tx.init(params), params)
    lr0 = 0.005 * (1 - 1 / 100) ** 0.9  # poly at it = 1
    base = -lr0 * (2.0 + 1e-4 * 1.0)
    for path, mult in ((("fss", "layer0.0", "kernel"), 1), (("fss", "layer3", "0", "conv1", "kernel"), 1),
                       (("fss", "down_conv.0", "kernel"), 10), (("fss", "fem", "cls.3", "bias"), 10),
                       (("quality", "inc", "kernel"), 10)):
        leaf = updates
        for k in path:
            leaf = leaf[k]
        np.testing.assert_allclose(leaf, mult * base, rtol=1e-6, err_msg=str(path))


def test_class_miou_is_the_mean_of_per_class_ious():
    """Two validation batches; class 3: inter 2 + 4 / union 4 + 4 = 0.75; class 7: 1 / 4 = 0.25; class mIoU
    0.5, pooled IoU (2 + 4 + 1) / (4 + 4 + 4) = 7 / 12."""
    def vec(**kv):
        v = np.zeros(256)
        for k, x in kv.items():
            v[int(k[1:])] = x
        return v

    acc = {"loss": [1.0, 3.0], "inter": [3.0, 4.0], "union": [8.0, 4.0],
           "class_inter": [vec(c3=2, c7=1), vec(c3=4)], "class_union": [vec(c3=4, c7=4), vec(c3=4)],
           "class_count": [vec(c3=1, c7=1), vec(c3=1)]}
    out = trainer._summarise(acc)
    assert out["loss"] == 2.0 and out["iou"] == pytest.approx(7 / 12) and out["miou"] == pytest.approx(0.5)
    assert set(out) == {"loss", "iou", "miou"}


def test_a_trunk_only_import_is_told_from_a_full_one():
    """`import-weights --trunk-only` writes only layer0..layer4: the trainer merges it into the random head."""
    current = {"params": {"layer0.0": {"kernel": 0}, "layer4": {"0": {"kernel": 0}}, "down_conv.0": {"kernel": 0}},
               "batch_stats": {"layer0.1": {"mean": 0}}}
    trunk = {"params": {"layer0.0": {"kernel": 1}, "layer4": {"0": {"kernel": 1}}},
             "batch_stats": {"layer0.1": {"mean": 1}}}
    assert trainer.is_trunk_only(trunk, current)
    assert not trainer.is_trunk_only(current, current) and not trainer.is_trunk_only({}, current)
    assert not trainer.is_trunk_only(trunk, trunk)  # a module that is all trunk: a full import
