"""`make demo`'s phase 4 (simulated trials): baseline choice, the trials' settings from the synthetic root,
outputs and resuming."""

from __future__ import annotations

import json
import os
import sys

import pytest

pytest.importorskip("pybullet")

from fsg_jax import demo  # noqa: E402
from fsg_jax.eval.metrics import accuracy_cell  # noqa: E402
from fsg_jax.sim import trials as sim  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import test_predict_cli  # noqa: E402


def table2(**semgr_sem):
    return {row: {"test_novel": {"A_SemGR": accuracy_cell(a, 10), "A_Sem": accuracy_cell(b, 10)},
                  "test_similar": {"A_SemGR": accuracy_cell(10 - a, 10), "A_Sem": accuracy_cell(b, 10)}}
            for row, (a, b) in semgr_sem.items()}


def test_best_baseline_is_the_highest_novel_a_semgr():
    t = table2(fsgnet=(9, 9), ggcnn_fss=(3, 5), grconvnet_fss=(4, 1), backbone_fss=(4, 2))
    assert demo.best_baseline(t) == "backbone_fss"  # tie on A_SemGR with grconvnet_fss: higher A_Sem wins
    assert demo.best_baseline(t, "test_similar") == "ggcnn_fss"
    assert demo.best_baseline(table2(fsgnet=(1, 1))) is None


def write_root(root, classes=32, seed=0, resolution=(160, 90), meshes=None):
    from fsg_jax.data.synth_library import build_class_specs

    os.makedirs(root, exist_ok=True)
    specs = [{"mesh": m} for m in (meshes or [c.mesh for c in build_class_specs(classes, seed)])]
    with open(os.path.join(root, "synthetic.json"), "w") as f:
        json.dump({"classes": classes, "seed": seed, "resolution": list(resolution), "class_specs": specs}, f)
    return str(root)


def test_synthetic_settings_follow_the_dataset(tmp_path):
    s = sim.synthetic_settings(write_root(tmp_path / "a", seed=3))
    assert (s["num_classes"], s["library_seed"], s["resolution"], s["frame_width"]) == (32, 3, (160, 90), 160)
    assert 0.32 <= s["camera_height_m"] <= 0.40 and 5 <= s["camera_tilt_deg"] <= 35
    from fsg_jax.sim.protocol import TrialConfig

    cfg = TrialConfig(**s)
    assert cfg.camk[0, 2] == pytest.approx(638.43517329 * 160 / 1280)  # Kinect camK scaled like `synth --resolution`
    with pytest.raises(ValueError, match="class library differs"):
        sim.synthetic_settings(write_root(tmp_path / "b", meshes=["x.obj"] * 32))
    with pytest.raises(FileNotFoundError, match="--synthetic-root"):
        sim.synthetic_settings(str(tmp_path / "nowhere"))


def test_sim_phase_runs_fsgnet_and_the_best_baseline_and_resumes(tmp_path, tmp_path_factory, monkeypatch):
    wd = test_predict_cli.workdir.__wrapped__(tmp_path_factory)
    root = write_root(tmp_path / "graspnet")
    out = str(tmp_path / "out")
    rows = {"fsgnet": [wd], "backbone_fss": [wd], "ggcnn_fss": [str(tmp_path / "missing"), wd]}
    t2 = table2(fsgnet=(5, 5), backbone_fss=(4, 4), ggcnn_fss=(2, 9))
    r = demo.simulate(out, root, rows, t2, trials=1, progress=False, strip_attempts=1)
    assert set(r["results"]) == {"fsgnet", "backbone_fss"}
    for model, res in r["results"].items():
        assert res["summary"]["A_Sem"]["n"] == 4  # one trial with all 4 novel classes of the 32-class library
        assert sorted(a["target_class"] for a in res["attempts"]) == [28, 29, 30, 31]
        assert res["config"]["resolution"] == [160, 90] and res["config"]["num_classes"] == 32
        for name in ("table.md", "table.csv", "results.json", "attempts.csv", "strip.png"):
            assert os.path.isfile(os.path.join(out, "sim", model, name)), (model, name)
    assert sorted(os.listdir(os.path.join(out, "sim"))) == ["backbone_fss", "fsgnet", "sim_table.csv", "sim_table.json",
                                                           "sim_table.md"]  # no .partial left
    assert "| fsgnet | 4 |" in r["markdown"] and "| backbone_fss | 4 |" in r["markdown"]

    def no_rerun(*args, **kwargs):
        raise AssertionError("a finished model was simulated again")

    monkeypatch.setattr(sim, "run_trials", no_rerun)
    again = demo.simulate(out, root, rows, t2, trials=1, progress=False, strip_attempts=1)
    assert again["markdown"] == r["markdown"]
    assert again["results"]["fsgnet"]["summary"] == json.loads(json.dumps(r["results"]["fsgnet"]["summary"]))


def test_demo_folds_cover_every_train_class_and_each_fold_can_validate(monkeypatch):
    frames = {"train": {c: list(range(6)) for c in range(10)},
              "test_seen": {0: list(range(6)), 3: list(range(7)), 5: list(range(6)), 8: list(range(6)), 9: [0, 1]}}

    class FakeDataset:
        def __init__(self, path):
            self.path = path

        def class_frames(self, split):
            return frames[split]

    monkeypatch.setattr(demo, "OfflineDataset", FakeDataset)
    folds = demo.demo_folds("somewhere")
    assert sorted(c for f in folds for c in f) == list(range(10))  # every train class, once
    assert [f[0] for f in folds] == [0, 3, 5, 8]  # each fold leads with a class test_seen validates (>= 6 frames)
    assert folds == [[0, 1, 7], [3, 2, 9], [5, 4], [8, 6]]  # validated first, then the rest dealt round-robin
    frames["test_seen"] = {0: list(range(6)), 3: list(range(6)), 9: [0]}
    with pytest.raises(ValueError, match="too few to validate four folds"):
        demo.demo_folds("somewhere")


def test_demo_stage_configs_wire_scenes_folds_and_checkpoint_rules():
    folds = [[0, 4], [1, 5], [2, 6], [3, 7]]
    q = demo.stage_config("quality", "/data", "/r", folds)
    assert q.init.fss == "/r/fss_fold3" and q.init.backbone == "/r/backbone"
    assert q.data.train_scenes == demo.QUALITY_SCENES and q.data.folds == folds and q.data.quality_classes == "all"
    f = demo.stage_config("fss_fold1", "/data", "/r", folds)
    assert f.data.fold == 1 and f.data.train_scenes == demo.FSS_SCENES and f.train.best_metric == "iou"
    assert not set(demo.FSS_SCENES) & set(demo.QUALITY_SCENES)
    assert demo.stage_config("backbone", "/data", "/r", folds).train.best_metric == "loss"


def test_a_failed_check_fails_the_demo_and_is_named(capsys):
    lines = ["test_similar: FSG-Net A_SemGR 60.0 % vs best baseline ggcnn_fss 50.0 % -> PASS",
             "test_novel: FSG-Net A_Sem 20.0 % (95 % CI low 15.0) vs random object 25.0 % -> FAIL",
             "test_novel: FSG-Net row missing"]
    assert demo.verdict(lines) == 1
    err = capsys.readouterr().err
    assert "random object 25.0 % -> FAIL" in err and "FSG-Net row missing" in err and "-> PASS" not in err
    assert demo.verdict(lines, strict=False) == 0  # --no-strict: reported, not failed
    assert "-> FAIL" in capsys.readouterr().err
    assert demo.verdict(lines[:1]) == 0 and capsys.readouterr().err == ""


def test_demo_configs_load_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no experiments/ here
    cfg = demo.stage_config("fss_pfenet_fold2", "/data", "/r", [[0], [1], [2], [3]])
    assert (cfg.model.fss_name, cfg.data.fold, cfg.data.path) == ("pfenet", 2, "/data")
