"""Table writer on a tiny run: stub rows with known outcomes -> Table II cells; `run_tables` plumbing."""

from __future__ import annotations

import csv
import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from test_evaluate import OTHER_C, SPEC, TARGET_C, StubRunner, frame  # noqa: E402

from fsg_jax.data.episodes import InMemoryDataset  # noqa: E402
from fsg_jax.eval import evaluate as ev  # noqa: E402
from fsg_jax.eval.tables import write_tables  # noqa: E402


def test_tables_from_a_tiny_run(tmp_path):
    ds = InMemoryDataset({"test_similar": [frame(i) for i in range(3)], "test_novel": [frame(i) for i in range(3)]},
                         min_class_pixels=100)
    stubs = {"fsgnet": StubRunner(*TARGET_C, 0.0, 30.0),  # perfect
             "ggcnn_fss": StubRunner(*OTHER_C, 0.0, 30.0),  # wrong object, good grasp
             "backbone_fss": StubRunner(*TARGET_C, np.deg2rad(40), 30.0)}  # 40 deg off
    results = {"table2": {}, "fss": {}}
    for row, runner in stubs.items():
        for split in ("test_similar", "test_novel"):
            spec = ev.EvalSpec(**{**SPEC.__dict__, "split": split})
            results["table2"].setdefault(row, {})[split] = ev.evaluate(ds, runner, spec, progress=False)["accuracy"]
    paths = write_tables(results, tmp_path, plot=False)
    rows = {(r["split"], r["model"], r["metric"]): r for r in csv.DictReader(open(paths["table2_csv"]))}
    expect = {"fsgnet": (100, 100, 100), "ggcnn_fss": (0, 0, 100), "backbone_fss": (0, 0, 0)}
    for model, accs in expect.items():
        for metric, acc in zip(("A_Sem", "A_SemGR", "A_AgnGR"), accs):
            for split in ("test_similar", "test_novel"):
                r = rows[(split, model, metric)]
                assert float(r["accuracy_pct"]) == acc and int(r["n"]) == 3
    assert rows[("test_similar", "fsgnet", "A_SemGR")]["paper_pct"] == "43.51"
    assert rows[("test_novel", "grconvnet_fss", "A_Sem")]["accuracy_pct"] == ""  # not run: empty
    md = paths["markdown"].read_text()
    assert "| FSG-Net | 3 | 100.0 [43.9, 100.0] | 51.54" in md  # Wilson interval of 3/3
    assert "| GR-ConvNet + FSS | — |" in md


def test_run_tables_plumbing(tmp_path):
    """run_tables over a tiny FSG-Net work dir: rows run, a missing row is '—', a second run resumes."""
    import ml_collections

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from test_predict_cli import SIZE  # noqa: F401
    import test_predict_cli

    from fsg_jax.data.episodes import toy_dataset
    from fsg_jax.eval.run_tables import run_tables

    workdir = test_predict_cli.workdir.__wrapped__(_Factory(tmp_path))
    ds = toy_dataset(seed=1, frames={"test_similar": 6, "test_novel": 6, "test_seen": 6}, min_class_pixels=64)
    for exs in ds._splits.values():
        for ex in exs:
            ex["camK"] = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    c = ml_collections.ConfigDict(type_safe=False)
    c.data_path = "unused"
    c.splits = ["test_similar", "test_novel"]
    c.eval = dict(episodes=3, fss_episodes=2, fss_shots=None, seed=3, batch_size=2, image_size=None, crop_size=None,
                  min_support_frames=1, unscorable="fail")
    c.rows = dict(fsgnet=dict(kind="fsgnet", workdirs=[workdir]),
                  backbone_fss=dict(kind="backbone_fss", workdirs=[workdir]),
                  ggcnn_fss=dict(kind="ggcnn_fss", workdirs=[str(tmp_path / "missing")]))
    c.fss = {}
    c.fss_split = "test_seen"
    c.pictures = 1
    c.oracle = False
    logs = []
    r = run_tables(c, str(tmp_path / "out"), progress=False, log=logs.append, ds=ds)
    assert set(r["results"]["table2"]) == {"fsgnet", "backbone_fss"}
    assert any("ggcnn_fss: skipped" in m for m in logs)
    for row in ("fsgnet", "backbone_fss"):
        for split in c.splits:
            recs = [json.loads(x) for x in open(tmp_path / "out" / "episodes" / f"{row}__{split}.jsonl")]
            cell = r["results"]["table2"][row][split]["A_AgnGR"]
            assert cell["n"] == 3 == len(recs) and cell["correct"] == sum(x["agn_gr"] for x in recs)
    assert sorted(os.listdir(tmp_path / "out" / "pictures")) == ["test_novel_episode000.png",
                                                                 "test_similar_episode000.png"]
    before = (tmp_path / "out" / "episodes" / "fsgnet__test_similar.jsonl").read_text()
    run_tables(c, str(tmp_path / "out"), progress=False, log=logs.append, ds=ds)
    assert (tmp_path / "out" / "episodes" / "fsgnet__test_similar.jsonl").read_text() == before
    assert (tmp_path / "out" / "tables.md").exists() and (tmp_path / "out" / "table2.png").exists()


class _Factory:
    def __init__(self, root):
        self.root = root

    def mktemp(self, name):
        p = self.root / name
        p.mkdir()
        return p


def test_demo_checks():
    from fsg_jax.demo import checks
    from fsg_jax.eval.metrics import accuracy_cell

    def row(sem, semgr, n=100):
        return {"A_Sem": accuracy_cell(sem, n), "A_SemGR": accuracy_cell(semgr, n), "A_AgnGR": accuracy_cell(90, n)}

    results = {"meta": {"random_object_A_Sem_test_similar_pct": 25.0, "random_object_A_Sem_test_novel_pct": 25.0},
               "table2": {"fsgnet": {"test_similar": row(60, 40), "test_novel": row(30, 20)},
                          "ggcnn_fss": {"test_similar": row(40, 30), "test_novel": row(40, 25)}}}
    lines = checks(results)
    assert lines[0].endswith("PASS") and "ggcnn_fss 30.0 %" in lines[0]
    assert lines[1].endswith("PASS")  # 60/100: CI low 50.2 > 25
    assert lines[2].endswith("FAIL")  # 20 < 25
    assert lines[3].endswith("FAIL")  # 30/100: CI low 21.9 < 25


def test_fss_configs_match_the_table_work_dirs():
    """Every few-shot module has one config with the fold as its argument, and the demo's work-dir names are
    the ones experiments/table2.py reads."""
    from fsg_jax.demo import FSS_MODULES, config_spec, main
    from fsg_jax.eval.run_tables import load_table_config
    from fsg_jax.train.config import load_config

    exp = os.path.join(os.path.dirname(__file__), "..", "..", "experiments")
    table = load_table_config(os.path.join(exp, "table2.py") + ":quick,runs=R")
    table_key = {"asgnet": "asgnet", "pfenet": "pfenet", "scl": "scl_pfenet"}
    for module, prefix in FSS_MODULES.items():
        for fold in range(4):
            assert table.fss[table_key[module]][str(fold)] == os.path.join("R", f"{prefix}{fold}_quick")
            file, arg = config_spec(f"{prefix}{fold}")
            cfg = load_config(os.path.join(exp, file) + ":" + arg)
            assert (cfg.stage, cfg.data.fold, cfg.model.fss_name) == ("fss", fold, module)
            assert cfg.data.shots == (1 if module == "scl" else 5)  # SCL trains 1-shot, as upstream
            assert ("build_layer4" in cfg.model.fss) == (module == "asgnet")  # PFENet's prior needs layer4
    assert config_spec("backbone") == ("backbone.py", "quick")
    assert load_config(os.path.join(exp, "fss_asgnet.py")).data.fold == 3
    with pytest.raises(ValueError, match="fold must be in 0..3, got 4"):
        load_config(os.path.join(exp, "fss_pfenet.py") + ":quick,fold=4")
    with pytest.raises(ValueError, match=r"fss_scl.py: unknown argument\(s\) \['flod'\]"):
        load_config(os.path.join(exp, "fss_scl.py") + ":quick,flod=1")
    with pytest.raises(SystemExit):
        main(["--out", "unused", "--fss-modules", "asgnet,psp"])


def test_tables_config_and_split_checks_come_before_any_evaluation(tmp_path):
    """Missing or unknown keys, a bad row kind and counts out of range name their key; no row to run, or a
    split the dataset lacks, fails before any work dir is loaded (the work dir here is an empty folder:
    loading it would fail differently)."""
    import ml_collections

    from fsg_jax.eval.run_tables import run_tables

    ds = InMemoryDataset({"test_similar": [frame(i) for i in range(3)]}, min_class_pixels=100)
    (tmp_path / "wd").mkdir()

    def config(**changes):
        c = ml_collections.ConfigDict(type_safe=False)
        c.data_path, c.splits, c.fss_split, c.pictures, c.fss = "unused", ["test_similar"], "test_seen", 0, {}
        c.oracle = False
        c.eval = dict(episodes=3, fss_episodes=2, fss_shots=None, seed=3, batch_size=2, image_size=None,
                      crop_size=None, min_support_frames=None, unscorable="fail")
        c.rows = dict(fsgnet=dict(kind="fsgnet", workdirs=[str(tmp_path / "wd")]))
        for key, value in changes.items():
            section, _, leaf = key.rpartition("__")
            (c[section] if section else c)[leaf] = value
        return c

    without_oracle, typo = config(), config(eval__episode=3)
    del without_oracle["oracle"]
    cases = [(without_oracle, r"^config: missing oracle \(its keys: data_path, splits, eval, rows, fss, fss_split, "
                              r"pictures, oracle\)$"),
             (typo, r"^config.eval: unknown episode \(its keys: episodes, "),
             (config(rows={"fsgnet": {"kind": "fsgnet"}}), r"^config.rows.fsgnet: missing workdirs "),
             (config(fss=None), r"^config.fss must be a dict \{module: \{fold: workdir\}\} \(\{\} for none\), got None$"),
             (config(rows={"fsgnet": {"kind": "fsg", "workdirs": []}}),
              r"^config.rows.fsgnet.kind must be one of fsgnet, backbone_fss, ggcnn_fss, grconvnet_fss, got 'fsg'$"),
             (config(eval__episodes=0), r"^config.eval.episodes must be an integer >= 1, got 0$"),
             (config(eval__batch_size=True), r"^config.eval.batch_size must be an integer >= 1, got True$"),
             (config(pictures=-1), r"^config.pictures must be an integer >= 0, got -1$"),
             (config(eval__unscorable="skip"), r"^config.eval.unscorable must be one of 'fail', 'exclude', got 'skip'$"),
             (config(splits=["test_similar", "test_novel"]), r"^split 'test_novel' is not in the dataset"),
             (config(rows={}), r"^no row to compute: every work dir of config.rows and config.fss is missing "
                               r"\(none configured\)"),
             (config(fss={"asgnet": {"0": str(tmp_path / "wd")}}, eval__fss_episodes=0),
              r"^config.eval.fss_episodes must be an integer >= 1, got 0$"),
             (config(rows={}, fss={"asgnet": {"0": str(tmp_path / "wd")}}), r"^split 'test_seen' is not in")]
    for c, message in cases:
        with pytest.raises(ValueError, match=message):
            run_tables(c, str(tmp_path / "out"), progress=False, log=lambda m: None, ds=ds)
    assert sorted(os.listdir(tmp_path)) == ["wd"]
