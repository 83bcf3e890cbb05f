"""The benchmarks' pure parts: input_pipeline.py's helpers (argument parsing, the device's items/s, the
measured-rates file), gpu.py's time budget and run_gpu.sh's wheel selection, and their sections of
docs/performance.md. Nothing is timed or compiled here (gpu.py's CPU dry run is `--platform cpu --tiny`)."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench():
    return load("input_pipeline")


def test_worker_and_stage_lists(bench):
    assert bench.parse_workers("1,2, 4") == [1, 2, 4]
    for bad in ("0,1", "two", ""):
        with pytest.raises(SystemExit, match="--workers"):
            bench.parse_workers(bad)
    assert bench.parse_stages("fss_asgnet,joint") == ["fss_asgnet", "joint"]
    with pytest.raises(SystemExit, match="fss"):  # the stage is named by its experiment file
        bench.parse_stages("fss")


def test_device_items_per_s_is_the_peak_share_over_the_flops_of_one_item(bench):
    # 8 TFLOP per step of 8 items = 1 TFLOP per item; 40 % of the H100's 989.4 bf16 TFLOP/s is 395.76 items/s
    rates = bench.device_rates(8e12, 8, 0.4)
    assert rates["bf16"] == pytest.approx(395.76)
    assert rates["fp32"] == pytest.approx(0.4 * 66.9)


def test_measured_rates_file_in_items_or_steps(bench, tmp_path):
    path = tmp_path / "gpu.json"
    path.write_text(json.dumps({"device": "H100", "stages": {"backbone": {"items_per_s": 120.0},
                                                            "fss_asgnet": {"steps_per_s": 5.0, "batch_size": 8}}}))
    assert bench.measured_rates(str(path)) == ("H100", {"backbone": 120.0, "fss_asgnet": 40.0})
    path.write_text(json.dumps({"stages": {"backbone": {"steps_per_s": 5.0}}}))  # no batch size
    with pytest.raises(SystemExit, match="gpu.json"):
        bench.measured_rates(str(path))


def test_performance_page_renders_the_results(tmp_path):
    rows = [{"stage": "backbone", "image_size": 721, "crop_size": 721, "batch_size": 4, "workers": w, "items": 8,
             "items_per_s": rate, "cpu_ms_per_item": 36.0, "loadavg_1min": 2.0} for w, rate in ((1, 25.0), (2, 50.0))]
    result = {"code": {"tree": "/x", "commit": "abc1234"}, "data": {"frames_train": 24, "frame_shape": [720, 1280]},
              "machine": {"cpus": 2, "loadavg_start": [2.0, 2.0, 2.0], "loadavg_end": [2.0, 2.0, 2.0]},
              "peak_fraction": 0.4, "peak_flops": {"bf16": 989.4e12}, "rows": rows,
              "device": {"backbone": {"step_flops": 4e12, "flops_per_item": 1e12, "items_per_s": {"bf16": 395.76}}}}
    (tmp_path / "input_pipeline_x.json").write_text(json.dumps(result))
    text = load("performance_doc").render(str(tmp_path))
    assert "## Input pipeline" in text and "1280x720 px" in text
    assert "| backbone | 721 (crop 721) | 4 | 2 | 8 | 50.0 | 36 | 2.00× | 2.0 |" in text
    assert "| backbone | 4 | 1 | 396 | - | 14.2 |" in text  # cores: 395.76 items/s x 36 CPU ms per item


def test_before_after_table_and_the_median_of_repeats(bench, tmp_path):
    runs = [{"workers": 2, "kind": "process", "items": 8, "items_per_s": x, "cpu_ms_per_item": c, "loadavg_1min": 1.0}
            for x, c in ((9.0, 100.0), (3.0, 300.0), (8.0, 110.0))]
    row = bench.summarise({"stage": "fss_asgnet"}, runs)
    assert (row["items_per_s"], row["items_per_s_best"], row["cpu_ms_per_item"], row["repeats"]) == (8.0, 9.0, 110.0, 3)
    base = {"stage": "fss_asgnet", "image_size": 721, "crop_size": 721, "batch_size": 8, "items": 8, "loadavg_1min": 1.0}
    before = {"code": {"commit": "aaa"}, "rows": [{**base, "workers": w, "items_per_s": r, "cpu_ms_per_item": 240.0}
                                                   for w, r in ((1, 4.0), (2, 7.0))]}
    after = {"code": {"commit": "bbb"}, "rows": [{**base, "kind": k, "workers": w, "items_per_s": r,
                                                  "cpu_ms_per_item": c, "repeats": 3}
                                                 for k, w, r, c in (("thread", 1, 6.0, 120.0), ("thread", 2, 9.0, 125.0),
                                                                    ("process", 1, 7.0, 118.0),
                                                                    ("process", 2, 13.3, 119.0))]}
    for name, d in (("before", before), ("after", after)):
        (tmp_path / f"input_pipeline_{name}.json").write_text(json.dumps(d))
    text = load("performance_doc").render(str(tmp_path))
    assert "| fss_asgnet | 240 | 120 | 118 | 4.00 | 6.00 | 7.00 | 7.00 | 9.00 | 13.3 | 1.90× |" in text  # no best
    assert "| fss_asgnet | 721 (crop 721) | 8 | process | 2 | 8 | 13.3 | 119 | 1.90× | 1.0 |" in text


def test_budget_skips_an_item_longer_than_what_is_left_and_notes_it():
    gpu = load("gpu")
    budget = gpu.Budget(100.0)
    assert budget.allows("train", "train a")  # the first guess (45 s) fits in 100 s
    budget.spent("train", 80.0)  # an item of that kind took 80 s
    budget.t0 -= 30.0  # 30 s have passed: 70 s left < 80 s
    assert not budget.allows("train", "train b")
    assert budget.allows("loader", "loader b")  # another kind's guess (10 s) still fits
    assert [s["item"] for s in budget.skipped] == ["train b"] and budget.skipped[0]["expected_s"] == 80.0


def test_performance_page_renders_a_gpu_file():
    doc = load("performance_doc")
    d = {"machine": {"devices": ["cuda:0"], "torch_device": "cuda", "jax": "0.11.2", "torch": "2.11"},
         "elapsed_s": 400.0, "budget_s": 420.0,
         "predictor": [{"framework": "jax", "dtype": "bfloat16", "episode_per_s": 50.0, "cached_query_per_s": 120.0,
                        "compile_s": 30.0}],
         "train": [{"stage": "backbone", "dtype": "float32", "image_size": 721, "batch_size": 4,
                    "jax": {"device_steps_per_s": 20.0, "fed_steps_per_s": 10.0, "compile_s": 12.0},
                    "loader": {"items_per_s": 40.0}, "torch": {"steps_per_s": 8.0}}],
         "bn_ab": [{"stage": "backbone", "plain_steps_per_s": 20.0, "custom_vjp_steps_per_s": 15.0,
                    "custom_over_plain": 0.75}],
         "skipped": [{"item": "train joint bfloat16 (jax)", "expected_s": 50.0, "left_s": 10.0}], "errors": []}
    text = "\n".join(doc.gpu_section("gpu_h100.json", d))
    assert "| backbone | float32 | 721 | 4 | 20 | 10 | 40 | 8 | 2.50× | 12 |" in text  # JAX / PyTorch = 20 / 8
    assert "| backbone | 20 | 15 | 0.75× |" in text and "skipped (budget): train joint bfloat16 (jax)" in text


def test_run_gpu_installs_only_the_wheels_whose_distribution_is_missing(tmp_path):
    """The selection step of run_gpu.sh (its Python snippet), on empty files named like wheels."""
    script = (ROOT / "benchmarks" / "run_gpu.sh").read_text()
    snippet = script.split("<<'PYEOF'\n", 1)[1].split("\nPYEOF", 1)[0]
    for name in ("pytest-8.0.0-py3-none-any.whl", "no_such_dist_fsg-1.0-py3-none-any.whl"):
        (tmp_path / name).touch()
    out = subprocess.run([sys.executable, "-", str(tmp_path)], input=snippet, capture_output=True, text=True,
                         check=True).stdout.split()
    assert [pathlib.Path(w).name for w in out] == ["no_such_dist_fsg-1.0-py3-none-any.whl"]  # pytest is here


def test_bf16_tracks_relative_differences_inits_and_section(tmp_path):
    bf16 = load("bf16_tracks")
    row = bf16.summarise("angle", [2.0, 4.0, 1.0], [2.02, 3.0, 1.0])  # |bf16 - f32| / |f32| per step
    assert row["rel_diff"] == pytest.approx([0.01, 0.25, 0.0])
    assert (row["first_rel_diff"], row["max_rel_diff"], row["last_rel_diff"]) == pytest.approx((0.01, 0.25, 0.0))
    data = str(tmp_path / "data")
    c = bf16.stage_config("quality", data, "bfloat16", 3, {"backbone": "/w/b", "fss_asgnet": "/w/f"})
    assert (c.init.backbone, c.init.fss, c.train.compute_dtype, c.train.num_steps, c.train.log_every) == \
        ("/w/b", "/w/f", "bfloat16", 3, 1)
    with pytest.raises(SystemExit, match="quality starts from fss_asgnet"):  # an earlier stage not run
        bf16.stage_config("quality", data, "float32", 3, {"backbone": "/w/b"})
    (tmp_path / "bf16_tracks.json").write_text(json.dumps(
        {"steps": 3, "machine": {"device": "cpu:0", "jax": "0.10.2"}, "stages": [row]}))
    text = load("performance_doc").render(str(tmp_path))
    assert "## Mixed precision" in text
    assert "| angle | 3 | 2 / 2.02 | 1 / 1 | 1.00 % | 25.00 % (step 2) | 0.00 % |" in text
