"""Config loading and validation: every bad key, type, range, file or `:arg` is exit status 2 from
`fsg-jax train` with one line naming it, before anything is built (no step compiled, no work dir written);
good overrides keep the field's type."""

import os

import pytest

from fsg_jax.cli import main
from fsg_jax.train import trainer
from fsg_jax.train.config import experiment_path, load_config, validate_config

BACKBONE = experiment_path("backbone.py:quick")


@pytest.fixture
def train_cli(tmp_path, monkeypatch, capsys):
    """`fsg-jax train --config SPEC --workdir W *overrides` -> (exit status, stderr); training must not start."""
    def no_training(*args, **kwargs):
        raise AssertionError("the config reached the trainer")

    monkeypatch.setattr(trainer, "train", no_training)

    def run(spec, *overrides):
        workdir = tmp_path / "w"
        status = main(["train", "--config", spec, "--workdir", str(workdir), "--no-progress", *overrides])
        assert not workdir.exists()  # nothing written
        err = capsys.readouterr().err
        assert err.startswith("fsg-jax train: error: ") and err.count("\n") == 1, err
        return status, err

    return run


@pytest.mark.parametrize("override, named", [
    ("--config.train.nmu_steps=3", "--config.train.nmu_steps: no key 'nmu_steps'; did you mean 'num_steps'?"),
    ("--config.trian.num_steps=3", "--config.trian.num_steps: no key 'trian'; did you mean 'train'?"),
    ("--config.train.num_steps.x=3", "--config.train.num_steps.x: the parent of 'x' is a int"),
    ("--config.model.backbone.filtres=[4]", "config.model.backbone: Backbone has no field(s) ['filtres']"),
    ("--config.init.backbon=runs/b", "config.init: unknown module(s) ['backbon']"),
])
def test_a_bad_key_is_named(train_cli, override, named):
    status, err = train_cli(BACKBONE, override)
    assert status == 2 and named in err


@pytest.mark.parametrize("override, named", [
    ("--config.train.num_steps=abc", "--config.train.num_steps=abc: expected int (like 150), got str"),
    ("--config.optimizer.lr=abc", "--config.optimizer.lr=abc: expected float (like 0.003), got str"),
    ("--config.train.num_steps=2.5", "--config.train.num_steps=2.5: expected int (like 150), got float"),
    ("--config.data.augment=maybe", "--config.data.augment=maybe: expected bool (like True), got str"),
    ("--config.data.folds=3", "--config.data.folds=3: expected list"),
    ("--config.init.backbone=7", "config.init.backbone must be a work dir (str), got 7"),
    ("--config.data.crop_size=big", "config.data.crop_size must be int or None, got str 'big'"),
    ("--config.init.allow_random=1", "--config.init.allow_random=1: expected bool (like False), got int"),
])
def test_a_bad_type_is_named(train_cli, override, named):
    status, err = train_cli(BACKBONE, override)
    assert status == 2 and named in err


@pytest.mark.parametrize("override, named", [
    ("--config.train.log_every=0", "config.train.log_every must be >= 1, got 0"),
    ("--config.train.ckpt_every=0", "config.train.ckpt_every must be >= 1, got 0"),
    ("--config.train.num_steps=0", "config.train.num_steps must be >= 1, got 0"),
    ("--config.train.batch_size=-4", "config.train.batch_size must be >= 1, got -4"),
    ("--config.train.val_every=-1", "config.train.val_every must be >= 0, got -1"),
    ("--config.train.val_every_epochs=0", "config.train.val_every_epochs must be >= 1, got 0"),
    ("--config.train.val_steps=0", "config.train.val_steps must be >= 1, got 0"),
    ("--config.data.val_view=whole", "config.data.val_view must be one of 'crop', 'letterbox', got 'whole'"),
    ("--config.data.shots=0", "config.data.shots must be >= 1, got 0"),
    ("--config.data.fold=4", "config.data.fold must be in 0..3, got 4"),
    ("--config.optimizer.lr=-1e-3", "config.optimizer.lr must be >= 0, got -0.001"),
    ("--config.optimizer.lr=1e999", "config.optimizer.lr must be finite, got inf"),
    ("--config.optimizer.clip_norm=0", "config.optimizer.clip_norm must be > 0 or None, got 0"),
    ("--config.optimizer.name=adamw", "config.optimizer.name must be one of 'adam', 'sgd', got 'adamw'"),
    ("--config.model.fss_name=psp", "config.model.fss_name must be one of 'asgnet', 'pfenet', 'scl', "
                                    "'prototype_fss', got 'psp'"),
    ("--config.data.quality_classes=some", "config.data.quality_classes must be one of 'paper', 'upstream', 'all'"),
    ("--config.stage=nope", "unknown stage 'nope'"),
    ("--config.optimizer.head_lr_mult=0", "config.optimizer.head_lr_mult must be > 0, got 0"),
    ("--config.loss.quality_loss=mse", "config.loss.quality_loss must be one of 'smooth_l1', 'ce', got 'mse'"),
    ("--config.train.num_epochs=0", "config.train.num_epochs must be >= 1, got 0"),
    ("--config.train.frozen=['(']", "config.train.frozen: '(' is not a regex"),
    ("--config.init.width=runs/w", "config.init.width: stage 'backbone' has no module 'width'"),
])
def test_a_bad_range_is_named(train_cli, override, named):
    status, err = train_cli(BACKBONE, override)
    assert status == 2 and named in err


def test_bad_files_and_arguments_are_named(train_cli, tmp_path):
    status, err = train_cli(str(tmp_path / "nowhere.py"))
    assert status == 2 and "nowhere.py (experiment config) does not exist" in err
    (tmp_path / "empty.py").write_text("x = 1\n")
    status, err = train_cli(str(tmp_path / "empty.py"))
    assert status == 2 and "empty.py (experiment config) has no get_config(arg)" in err
    status, err = train_cli(experiment_path("backbone.py:quik"))
    assert status == 2 and "backbone.py: unknown argument(s) ['quik']; it takes quick" in err
    status, err = train_cli(experiment_path("fss_asgnet.py:quick,fold=x"))
    assert status == 2 and "fss_asgnet.py: argument fold must be an integer, got 'x'" in err
    status, err = train_cli(experiment_path("fss_asgnet.py:quick=yes"))
    assert status == 2 and "argument quick is a flag" in err
    status, err = train_cli(experiment_path("fss_scl.py:quick,fold=9"))
    assert status == 2 and "config.data.fold must be in 0..3, got 9" in err
    status, err = train_cli(BACKBONE, "--config.train.num_steps")
    assert status == 2 and "must look like --config.key=value" in err


def test_good_overrides_keep_the_field_types():
    c = load_config(BACKBONE, ["--config.optimizer.lr=1", "--config.data.crop_size=64", "--config.data.path=123",
                               "--config.init.backbone=runs/b", "--config.model.backbone.filters=[2, 4, 8, 16, 32]",
                               "--config.train.frozen=['^backbone/down']", "--config.data.augment=False"])
    assert c.optimizer.lr == 1.0 and isinstance(c.optimizer.lr, float)
    assert c.data.crop_size == 64 and c.data.path == "123" and c.init.backbone == "runs/b"
    assert list(c.model.backbone.filters) == [2, 4, 8, 16, 32] and c.model.backbone.internal_size == 64
    assert list(c.train.frozen) == ["^backbone/down"] and c.data.augment is False


def test_every_key_is_in_the_file_and_the_paper_fss_recipe():
    """Every key the trainer reads is written in the experiment file (no default elsewhere), and
    fss_asgnet's paper recipe in upstream's units."""
    c = load_config(BACKBONE)
    assert c.train.num_epochs is None and c.optimizer.head_lr_mult == 1.0
    assert c.loss.quality_loss == "smooth_l1" and c.init.allow_random is False and c.train.frozen == []
    del c.optimizer["head_lr_mult"]
    with pytest.raises(ValueError, match=r"config.optimizer.head_lr_mult is missing"):
        validate_config(c)
    assert load_config(BACKBONE, ["--config.optimizer.head_lr_mult=2"]).optimizer.head_lr_mult == 2
    p = load_config(experiment_path("fss_asgnet.py"))
    assert (p.train.num_epochs, p.train.batch_size, p.train.best_metric) == (15, 8, "miou")
    assert (p.optimizer.lr, p.optimizer.head_lr_mult, p.optimizer.schedule) == (0.005, 10.0, "poly")
    assert (p.optimizer.power, p.optimizer.momentum, p.optimizer.weight_decay) == (0.9, 0.9, 1e-4)
    steps = load_config(experiment_path("fss_asgnet.py"),
                        ["--config.train.num_epochs=None", "--config.train.num_steps=2"])
    assert steps.train.num_epochs is None and steps.train.num_steps == 2
    assert load_config(experiment_path("quality.py"), ["--config.loss.quality_loss=ce"]).loss.quality_loss == "ce"
    assert load_config(experiment_path("quality.py:loss=ce")).loss.quality_loss == "ce"  # the paper's comparison


def test_every_experiment_validates():
    exp = os.path.dirname(experiment_path("x"))
    for name in sorted(os.listdir(exp)):
        if name.endswith(".py") and name != "table2.py":
            for arg in ("", ":quick"):
                c = load_config(os.path.join(exp, name) + arg)
                assert c.data.path == ("synthetic_out" if arg else "graspnet_offline")
                assert not [k for k in c.data.keys() if k.startswith("toy")]  # test keys live in tests/
    table = load_config(experiment_path("table2.py:quick,runs=R"), check_stage=False)
    assert table.rows.fsgnet.workdirs == ["R/quality_quick", "R/angle_quick", "R/width_quick"]


@pytest.mark.parametrize("overrides, named", [
    (["--config.loss.width_bin_weights=upweighted"],
     "config.loss.width_bin_weights must be one of 'paper', 'upstream' or a list, got 'upweighted'"),
    (["--config.model.width.unit=px"], "config.model.width.unit must be 'mm' to train stage 'width'"),
    (["--config.model.width.num_classes=17", "--config.loss.width_bin_weights=upstream"],
     "config.loss.width_bin_weights: class weights: 16 weights for 17 bins (model.width.num_classes = 17)"),
])
def test_width_head_rules_are_named(overrides, named):
    validate_config(load_config(experiment_path("width.py:quick"), ["--config.loss.width_bin_weights=upstream"]))
    with pytest.raises(ValueError) as err:
        validate_config(load_config(experiment_path("width.py:quick"), overrides))
    assert named in str(err.value)
