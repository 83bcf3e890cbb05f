"""Pins fsg_jax/eval/tables.py: Table II and the few-shot table as Markdown / CSV / JSON, and the bar chart."""

import csv
import json

import numpy as np
import pytest

from fsg_jax.eval import tables as T
from fsg_jax.eval.metrics import AccuracyTable, SegmentationIoU, wilson_interval


def _fss_from_masks():
    """SCL-PFENet entry built from accumulators: one 2x2 episode per fold (classes 0, 14, 27, 52)."""
    folds = {}
    gt = np.array([[1, 1], [0, 0]])
    # fg IoU 2/3, 1/2, 1/2, 1; bg IoU 1/2, 2/3, 0, 1.
    preds = [np.array([[1, 1], [1, 0]]), np.array([[1, 0], [0, 0]]), np.ones((2, 2), int), gt]
    for f, (cls, pred) in enumerate(zip((0, 14, 27, 52), preds)):
        folds[f] = SegmentationIoU()
        folds[f].add(pred, gt, cls)
    return T.fss_module_result(folds, {0: [0], 1: [14], 2: [27], 3: [52]})


def _results():
    acc = AccuracyTable()
    hit = {"sem": True, "loc": True, "sem_gr": True, "agn_gr": True, "scorable": True}
    miss = {"sem": False, "loc": False, "sem_gr": False, "agn_gr": False, "scorable": True}
    located = {"sem": True, "loc": True, "sem_gr": False, "agn_gr": True, "scorable": True}
    turned = {**miss, "loc": True}  # right place, angle off by more than 30 deg
    unscorable = {**miss, "scorable": False}
    # FSG-Net, similar: 10 episodes, 6 hits, 2 located-only, 1 turned, 1 unscorable -> A_Sem 80, A_Loc 90,
    # A_SemGR 60, A_AgnGR 80 %.
    acc.add_many("fsgnet", "test_similar", [hit] * 6 + [located] * 2 + [turned, unscorable])
    # GG-CNN + FSS, novel: 4 episodes, all misses.
    acc.add_many("ggcnn_fss", "test_novel", [miss] * 4)
    return {
        "meta": {"dataset": "synthetic-tiny", "seed": 0},
        "table2": acc.results(),
        "fss": {"asgnet": {"fold_miou": {0: 0.5, 1: 0.4, 2: 0.45, 3: 0.35},
                           "n_episodes": {0: 100, 1: 100, 2: 100, 3: 100}},
                "pfenet": {"fold_miou": {0: 0.3}, "n_episodes": {0: 100}},
                "scl_pfenet": _fss_from_masks()},
    }


def test_paper_numbers_are_the_papers():
    # fsgnet-paper.md, Table II, verbatim.
    assert T.PAPER_TABLE2["test_similar"]["fsgnet"] == {"A_Sem": 51.54, "A_SemGR": 43.51, "A_AgnGR": 93.88}
    assert T.PAPER_TABLE2["test_novel"]["fsgnet"] == {"A_Sem": 49.44, "A_SemGR": 40.95, "A_AgnGR": 94.42}
    assert T.PAPER_TABLE2["test_similar"]["ggcnn_fss"]["A_AgnGR"] == 89.19
    assert T.PAPER_TABLE2["test_novel"]["grconvnet_fss"] == {"A_Sem": 40.05, "A_SemGR": 28.04, "A_AgnGR": 73.74}
    assert T.PAPER_TABLE2["test_novel"]["backbone_fss"] == {"A_Sem": 30.42, "A_SemGR": 18.77, "A_AgnGR": 67.95}
    assert T.PAPER_FSS_MIOU == {"pfenet": None, "scl_pfenet": None, "asgnet": 45.9}


def test_markdown_text():
    md = T.tables_markdown(_results())
    lo, hi = wilson_interval(6, 10)
    w8, w9 = wilson_interval(8, 10), wilson_interval(9, 10)
    expected_row = (f"| FSG-Net | 10 | 80.0 [{100 * w8[0]:.1f}, {100 * w8[1]:.1f}] | 51.54 | "
                    f"90.0 [{100 * w9[0]:.1f}, {100 * w9[1]:.1f}] | 60.0 [{100 * lo:.1f}, {100 * hi:.1f}] | 43.51 | 80.0 [")
    assert expected_row in md and md.split(expected_row)[1].split("\n")[0].endswith("| 93.88 | 1 / 10 |")
    assert ("| Model | n | A_Sem ours | A_Sem paper | A_Loc ours | A_SemGR ours | A_SemGR paper | A_AgnGR ours | "
            "A_AgnGR paper | unscorable |") in md
    assert "| GGCNN + FSS | — | — | 41.83 | — | — | 30.24 | — | 89.19 | — |" in md  # not run on similar
    assert "the paper's literal reading" in md and "count as failures of A_Sem, A_Loc and A_SemGR" in md
    assert "| GGCNN + FSS | 4 | 0.0 [0.0, 49.0] | 43.32 |" in md
    assert "| FSG-Net Backbone + FSS | — | — | 30.42 | — | — | 18.77 | — | 67.95 | — |" in md
    assert "| ASGNet | 50.0 | 40.0 | 45.0 | 35.0 | 42.5 | 45.9 | — | 100/100/100/100 |" in md
    assert "| PFENet | 30.0 | — | — | — | — | n/r | — | 100/—/—/— |" in md
    assert "| SCL-PFENet | 66.7 | 50.0 | 50.0 | 100.0 | 66.7 | n/r | 60.4 | 1/1/1/1 |" in md
    assert "Paper: Barcellona et al., ICRA 2023, Table II" in md and "dataset = synthetic-tiny" in md
    # The paper's row order in both split blocks.
    sim = md.index("### Similar")
    order = [md.index(f"| {label} |", sim) for _, label in T.TABLE2_MODELS]
    assert order == sorted(order)


def test_csv_rows(tmp_path):
    paths = T.write_tables(_results(), tmp_path, plot=False)
    assert "png" not in paths and not (tmp_path / "table2.png").exists()
    rows = list(csv.DictReader(open(paths["table2_csv"])))
    assert len(rows) == 2 * 4 * 4
    r = next(r for r in rows if r["model"] == "fsgnet" and r["split"] == "test_similar" and r["metric"] == "A_SemGR")
    assert (r["correct"], r["n"], float(r["accuracy_pct"]), float(r["paper_pct"])) == ("6", "10", 60.0, 43.51)
    assert float(r["ci_low_pct"]) == pytest.approx(100 * wilson_interval(6, 10)[0], abs=1e-4)
    missing = next(r for r in rows if r["model"] == "grconvnet_fss" and r["split"] == "test_novel" and r["metric"] == "A_Sem")
    assert missing["n"] == "" and missing["accuracy_pct"] == "" and float(missing["paper_pct"]) == 40.05
    fss = {r["module"]: r for r in csv.DictReader(open(paths["fss_csv"]))}
    assert float(fss["asgnet"]["mean_pct"]) == 42.5 and float(fss["asgnet"]["paper_mean_pct"]) == 45.9
    assert fss["pfenet"]["mean_pct"] == "" and fss["pfenet"]["fold1_pct"] == ""
    # SCL-PFENet from masks (see _fss_from_masks).
    assert float(fss["scl_pfenet"]["mean_pct"]) == pytest.approx(100 * (2 / 3 + 1 / 2 + 1 / 2 + 1) / 4, abs=1e-4)
    fb = [(2 / 3 + 1 / 2) / 2, (1 / 2 + 2 / 3) / 2, (1 / 2 + 0) / 2, 1.0]
    assert float(fss["scl_pfenet"]["fb_iou_mean_pct"]) == pytest.approx(100 * sum(fb) / 4, abs=1e-4)


def test_json_round_trip(tmp_path):
    res = _results()
    paths = T.write_tables(res, tmp_path, plot=False)
    loaded = json.load(open(paths["json"]))
    assert loaded["table2"] == json.loads(json.dumps(T.table2_records(res)))
    assert loaded["paper"]["table2_pct"] == T.PAPER_TABLE2
    # Feeding the stored results back reproduces the same tables (int fold keys became strings).
    assert T.tables_markdown(loaded["results"]) == T.tables_markdown(res)
    assert T.fss_records(loaded["results"]) == T.fss_records(res)


def test_png_is_a_real_chart(tmp_path):
    plt_image = pytest.importorskip("matplotlib.image")
    path = T.write_tables(_results(), tmp_path)["png"]
    assert path.stat().st_size > 20_000
    img = plt_image.imread(path)
    assert img.shape[0] > 400 and img.shape[1] > 1000
    colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 50  # bars, hatches, text: not a blank canvas


def test_drawing_leaves_the_callers_matplotlib_alone(tmp_path):
    matplotlib = pytest.importorskip("matplotlib")
    backend = matplotlib.rcParams["backend"]
    matplotlib.rcParams["backend"] = "svg"  # a caller's own backend (a notebook's, say)
    try:
        T.write_tables(_results(), tmp_path)
        assert matplotlib.rcParams["backend"] == "svg"  # no matplotlib.use("Agg") behind the caller's back
    finally:
        matplotlib.rcParams["backend"] = backend


def test_unknown_keys_are_rejected():
    with pytest.raises(ValueError, match="unknown model"):
        T.table2_records({"table2": {"FSG-Net": {}}})
    with pytest.raises(ValueError, match="unknown module"):
        T.fss_records({"fss": {"ASGNet": {}}})


def test_main_rewrites_from_a_stored_json(tmp_path, capsys):
    first = T.write_tables(_results(), tmp_path / "a", plot=False)
    assert T.main([str(first["json"]), str(tmp_path / "b"), "--no-plot"]) == 0
    assert (tmp_path / "b" / "tables.md").read_text() == first["markdown"].read_text()
    assert "| FSG-Net | 10 |" in capsys.readouterr().out


def test_excluded_unscorable_episodes_leave_the_semantic_denominators():
    acc = AccuracyTable(unscorable="exclude")
    acc.add_many("fsgnet", "test_novel", [{"sem": True, "loc": True, "sem_gr": True, "agn_gr": True, "scorable": True},
                                          {"sem": False, "loc": False, "sem_gr": False, "agn_gr": True,
                                           "scorable": False}])
    md = T.table2_markdown({"table2": acc.results()})
    assert "| FSG-Net | 1/2 | 100.0 [" in md and md.rstrip().endswith("| 1 / 2 |")  # A_AgnGR keeps both
    assert "are left out of the A_Sem, A_Loc and A_SemGR denominators" in md
    rec = next(r for r in T.table2_records({"table2": acc.results()})
               if r["model"] == "fsgnet" and r["split"] == "test_novel" and r["metric"] == "A_AgnGR")
    assert (rec["correct"], rec["n"], rec["unscorable"], rec["unscorable_rule"]) == (2, 2, 1, "exclude")


def test_fss_table_states_its_protocol_and_the_training_validation():
    """The best/ checkpoints' own validation (ASGNet's letterboxed 2,000 episodes) beside our evaluation."""
    res = {"meta": {"fss_split": "test_seen"},
           "fss": {"asgnet": {"fold_miou": {0: 0.5, 1: 0.4, 2: 0.45, 3: 0.35}, "n_episodes": {f: 100 for f in range(4)},
                              "fold_val_miou": {0: 0.5, 1: 0.42, 2: 0.46, 3: 0.34}, "shots": 5,
                              "fold_val_view": {f: "letterbox" for f in range(4)},
                              "fold_val_episodes": {f: 2000 for f in range(4)}}}}
    md = T.fss_markdown(res)
    assert "| ASGNet | 50.0 | 40.0 | 45.0 | 35.0 | 42.5 | 45.9 | — | 100/100/100/100 | 43.0 | letterbox, 2000 episodes |" in md
    assert "evaluated on test_seen, the episodes per fold given, 5 shots, the deterministic crop view" in md
    assert "whole frames letterboxed to 721, 2,000 episodes, every epoch" in md
    assert "| PFENet | — | — | — | — | — | n/r | — | — | — | — |" in md  # nothing recorded: dashes
