"""benchmarks/input_pipeline.py's pure helpers (argument parsing, the device's items/s, the measured-rates
file) and its section of docs/performance.md. Nothing is timed here."""

from __future__ import annotations

import importlib.util
import json
import pathlib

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
