"""`fsg-jax predict` end to end on a synthetic (toy) frame with a tiny random-init FSG-Net, and its errors."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from fsg_jax.cli import main

SIZE = 17  # model view


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A work dir (trainer layout) holding random fss / backbone / angle / width / quality of the tiny config."""
    import importlib.util

    from fsg_jax.train import checkpoint as ckpt
    from fsg_jax.train.trainer import build_models, init_variables
    from fsg_jax.train.stages import get_stage

    spec = importlib.util.spec_from_file_location("tiny_exp", os.path.join(os.path.dirname(__file__), "train",
                                                                              "tiny_experiment.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    config = mod.get_config("joint")
    config.data.image_size = SIZE
    models = build_models(config, get_stage("joint"))
    variables = init_variables(models, config)
    w = tmp_path_factory.mktemp("fsgnet")
    m = ckpt.manager(str(w / "best"), 1, items=("params", "meta"))
    ckpt.save(m, 1, variables, {"step": 1, "stage": "joint", "model": json.loads(config.model.to_json_best_effort())})
    m.close()
    (w / "config.json").write_text(config.to_json_best_effort())
    return str(w)


def write_frame(d, rng, name="q", classes=(0, 1, 2)):
    from fsg_jax.data.episodes import toy_example

    ex = toy_example(rng, (48, 64), list(classes))
    os.makedirs(d, exist_ok=True)
    cv2.imwrite(os.path.join(d, f"{name}_rgb.png"), cv2.cvtColor(ex["rgb"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(os.path.join(d, f"{name}_depth.png"), ex["depth"])
    return ex


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("inputs")
    rng = np.random.default_rng(0)
    q = write_frame(str(root), rng)
    sup = root / "support"
    sup.mkdir()
    for k in range(5):
        ex = write_frame(str(root / "tmp"), rng, f"s{k}", classes=(1, 3))
        cv2.imwrite(str(sup / f"s{k}.png"), cv2.cvtColor(ex["rgb"], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(sup / f"s{k}_mask.png"), ((ex["label"] == 2) * 255).astype(np.uint8))
    k = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    np.save(root / "K.npy", k)
    return {"root": root, "rgb": str(root / "q_rgb.png"), "depth": str(root / "q_depth.png"), "support": str(sup),
            "camk": str(root / "K.npy"), "K": k, "query": q}


def test_predict_end_to_end(workdir, inputs, tmp_path, capsys):
    out = tmp_path / "g.json"
    overlay = tmp_path / "overlay.png"
    rc = main(["predict", "--rgb", inputs["rgb"], "--depth", inputs["depth"], "--support", inputs["support"],
               "--checkpoint", workdir, "--camk", inputs["camk"], "--overlay", str(overlay), "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    g, k = r["grasp"], inputs["K"]
    assert r["supports"] == 5 and r["camk_source"] == inputs["camk"]
    # the grasp pixel is a pixel of the model view mapped back: crop 48 of 64 wide (left 8), scale 48/17
    s = 48 / SIZE
    u, v = (g["x"] - 8 + 0.5) / s - 0.5, (g["y"] + 0.5) / s - 0.5
    assert abs(u - round(u)) < 1e-9 and abs(v - round(v)) < 1e-9 and 0 <= round(u) < SIZE and 0 <= round(v) < SIZE
    z = inputs["query"]["depth"][int(round(g["y"])), int(round(g["x"]))] / 1000.0
    assert g["depth_m"] == pytest.approx(z)
    assert g["width_px"] == pytest.approx(g["width_mm"] / 1000 * k[0, 0] / z)
    assert g["jaw_px"] == pytest.approx(0.02 * k[0, 0] / z)
    assert g["theta_deg"] == pytest.approx(np.rad2deg(g["theta_rad"]))
    assert (g["width_mm"] - 5) % 10 == pytest.approx(0)  # a width bin centre
    p = r["pose_camera"]
    assert p["position_m"] == pytest.approx([(g["x"] - 31.5) * z / 80, (g["y"] - 23.5) * z / 80, z])
    rot = np.array(p["rotation"])
    assert np.allclose(rot.T @ rot, np.eye(3), atol=1e-9) and np.linalg.det(rot) == pytest.approx(1.0)
    assert np.allclose(rot[:, 0], [np.cos(g["theta_rad"]), -np.sin(g["theta_rad"]), 0])
    img = cv2.imread(str(overlay))
    assert img.shape == (48, 64, 3) and (img[..., 2] > 200).sum() > 5  # red rect drawn


def test_predict_batch_matches_single(workdir, inputs, tmp_path):
    qr, qd = tmp_path / "rgb", tmp_path / "depth"
    qr.mkdir(), qd.mkdir()
    for name in ("a", "b"):
        cv2.imwrite(str(qr / f"{name}.png"), cv2.imread(inputs["rgb"]))
        cv2.imwrite(str(qd / f"{name}.png"), cv2.imread(inputs["depth"], cv2.IMREAD_UNCHANGED))
    out = tmp_path / "batch.json"
    assert main(["predict", "--rgb", str(qr), "--depth", str(qd), "--support", inputs["support"], "--checkpoint",
                 workdir, "--camk", inputs["camk"], "--overlay", str(tmp_path / "ov"), "--json", str(out)]) == 0
    rs = json.loads(out.read_text())
    assert [os.path.basename(r["query"]["rgb"]) for r in rs] == ["a.png", "b.png"]
    assert rs[0]["grasp"] == rs[1]["grasp"]
    assert sorted(os.listdir(tmp_path / "ov")) == ["a_grasp.png", "b_grasp.png"]


def _err(capsys, argv):
    rc = main(argv)
    return rc, capsys.readouterr().err


def test_predict_bad_inputs(workdir, inputs, tmp_path, capsys):
    base = ["predict", "--checkpoint", workdir, "--support", inputs["support"]]
    # depth all zero
    zero = tmp_path / "zero.png"
    cv2.imwrite(str(zero), np.zeros((48, 64), np.uint16))
    rc, err = _err(capsys, base + ["--rgb", inputs["rgb"], "--depth", str(zero)])
    assert rc == 2 and str(zero) in err and "all zero" in err
    # mismatched sizes
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((40, 64), 500, np.uint16))
    rc, err = _err(capsys, base + ["--rgb", inputs["rgb"], "--depth", str(small)])
    assert rc == 2 and str(small) in err and "64x40" in err and "64x48" in err
    # a support mask with no foreground
    sup = tmp_path / "sup"
    sup.mkdir()
    for k in range(5):
        cv2.imwrite(str(sup / f"s{k}.png"), cv2.imread(os.path.join(inputs["support"], f"s{k}.png")))
        m = cv2.imread(os.path.join(inputs["support"], f"s{k}_mask.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(sup / f"s{k}_mask.png"), m * 0 if k == 3 else m)
    rc, err = _err(capsys, ["predict", "--checkpoint", workdir, "--support", str(sup), "--rgb", inputs["rgb"],
                            "--depth", inputs["depth"]])
    assert rc == 2 and str(sup / "s3_mask.png") in err and "no foreground" in err
    # a support image without its mask
    os.remove(sup / "s2_mask.png")
    rc, err = _err(capsys, ["predict", "--checkpoint", workdir, "--support", str(sup), "--rgb", inputs["rgb"],
                            "--depth", inputs["depth"]])
    assert rc == 2 and str(sup / "s2_mask.png") in err
    # a checkpoint dir that is not a work dir
    rc, err = _err(capsys, ["predict", "--checkpoint", str(tmp_path / "nope"), "--support", inputs["support"],
                            "--rgb", inputs["rgb"], "--depth", inputs["depth"]])
    assert rc == 2 and "nope" in err


def test_predict_cli_imports_no_jax():
    import subprocess
    import sys

    code = "import sys, fsg_jax.predict_cli, fsg_jax.eval.cli, fsg_jax.train.cli; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_predict_camk_and_checkpoint_errors_name_the_argument(workdir, inputs, tmp_path, capsys):
    base = ["predict", "--support", inputs["support"], "--rgb", inputs["rgb"], "--depth", inputs["depth"]]
    not_npy = tmp_path / "K.txt"
    not_npy.write_text("80 0 31.5\n0 80 23.5\n0 0 1\n")
    for bad in (not_npy, tmp_path / "K_obj.npy"):
        if bad.suffix == ".npy":
            np.save(bad, np.array([{"fx": 80}], dtype=object), allow_pickle=True)  # a pickled object array
        rc, err = _err(capsys, base + ["--checkpoint", workdir, "--camk", str(bad)])
        assert rc == 2 and err.count("\n") == 1 and str(bad) in err and "--camk" in err, err
        assert "pickle" not in err, err
    missing = tmp_path / "no_such_run"
    rc, err = _err(capsys, base + ["--checkpoint", str(missing)])
    assert rc == 2 and err.count("\n") == 1 and str(missing) in err and "--checkpoint" in err, err
    assert "config.init" not in err, err
    rc, err = _err(capsys, ["predict", "--checkpoint", workdir, "--rgb", inputs["rgb"], "--depth", inputs["depth"]])
    assert rc == 2 and "--support" in err, err


# ------------------------------------------------------------------ a released baseline alone (no supports)
@pytest.fixture(scope="module")
def grconvnet_release(tmp_path_factory):
    """A tiny GR-ConvNet pickled as upstream releases it, imported with `fsg-jax import-weights`."""
    torch = pytest.importorskip("torch")
    from fsg_jax.testing import torch_reference as tr

    tm = tr.randomize_(tr.TorchGRConvNet(4, 8, dropout=True, prob=0.1), seed=7)
    with torch.no_grad():
        tm.pos_output.bias.fill_(1.0)  # Q well above upstream's 0.2 threshold
    d = tmp_path_factory.mktemp("grconvnet")
    tr.save_as_upstream(tm, d / "epoch_30_iou_0.97", legacy=True)
    assert main(["import-weights", "--name", "grconvnet", "--pth", str(d / "epoch_30_iou_0.97"),
                 "--out", str(d / "ckpt")]) == 0
    return tm, str(d / "ckpt")


def test_predict_grconvnet_alone_matches_upstream_pipeline(grconvnet_release, tmp_path):
    """The CLI's grasp = upstream's pipeline written out here with PyTorch and scikit-image: centred crop,
    normalisation, forward pass, gaussian(...) of Q / angle / width, peak_local_max(min_distance=20, 0.2)."""
    import torch
    from skimage.feature import peak_local_max
    from skimage.filters import gaussian

    tm, ckpt = grconvnet_release
    rng = np.random.default_rng(3)
    h, w, size = 110, 130, 96
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    yy, xx = np.mgrid[:h, :w]
    depth = (700 + 60 * np.sin(xx / 9.0) * np.cos(yy / 7.0) + rng.integers(0, 5, (h, w))).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), depth)
    out, overlay = tmp_path / "g.json", tmp_path / "ov.png"
    assert main(["predict", "--model", "grconvnet", "--checkpoint", ckpt, "--rgb", str(tmp_path / "q.png"),
                 "--depth", str(tmp_path / "d.png"), "--size", str(size), "--overlay", str(overlay),
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    top, left = (h - size) // 2, (w - size) // 2
    assert r["view"] == {"top": top, "left": left, "crop": size, "size": size} and r["model"] == "grconvnet"
    # upstream, by hand
    d = depth[top:top + size, left:left + size] / 1000.0
    c = rgb[top:top + size, left:left + size] / 255.0
    x = np.concatenate([np.clip(d - d.mean(), -1, 1)[None], (c - c.mean()).transpose(2, 0, 1)])[None]
    with torch.no_grad():
        pos, cos, sin, wid = (t.numpy()[0, 0].astype(np.float64) for t in tm(torch.from_numpy(x.astype(np.float32))))
    q = gaussian(pos, 2.0, preserve_range=True)
    ang = gaussian(np.arctan2(sin, cos) / 2.0, 2.0, preserve_range=True)
    width = gaussian(wid * 150.0, 1.0, preserve_range=True)
    (row, col), = peak_local_max(q, min_distance=20, threshold_abs=0.2, num_peaks=1)
    g = r["grasp"]
    assert (g["x"], g["y"]) == (left + col, top + row)
    assert g["score"] == pytest.approx(q[row, col], abs=1e-4)
    assert g["theta_rad"] == pytest.approx(ang[row, col], abs=1e-4)
    assert g["width_px"] == pytest.approx(width[row, col], rel=1e-4) and g["jaw_px"] == pytest.approx(g["width_px"] / 2)
    assert g["depth_m"] == pytest.approx(depth[top + row, left + col] / 1000.0)
    assert r["pose_camera"]["closing_axis"] == pytest.approx([np.cos(g["theta_rad"]), -np.sin(g["theta_rad"]), 0])
    img = cv2.imread(str(overlay))
    assert img.shape == (h, w, 3) and ((img[..., 2] > 200) & (img[..., 1] < 60)).sum() > 5  # the red rectangle


def test_predict_baseline_argument_errors(grconvnet_release, inputs, tmp_path, capsys):
    _, ckpt = grconvnet_release
    rc, err = _err(capsys, ["predict", "--model", "grconvnet", "--checkpoint", ckpt, "--support", inputs["support"],
                            "--rgb", inputs["rgb"], "--depth", inputs["depth"]])
    assert rc == 2 and "--support" in err and "class-agnostic" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, err = _err(capsys, ["predict", "--model", "ggcnn", "--checkpoint", str(empty), "--rgb", inputs["rgb"],
                            "--depth", inputs["depth"]])
    assert rc == 2 and err.count("\n") == 1 and str(empty) in err and "import-weights" in err, err
    rc, err = _err(capsys, ["predict", "--model", "ggcnn", "--checkpoint", ckpt, "--rgb", inputs["rgb"],
                            "--depth", inputs["depth"]])  # GR-ConvNet weights are not GG-CNN's
    assert rc == 2 and err.count("\n") == 1 and ckpt in err, err


# ------------------------------------------------- one path: predict, the evaluation and the simulator agree
def test_predict_evaluation_and_simulator_give_the_same_grasp(workdir, inputs):
    """One query, one support folder, one work dir through `predict_files` (the CLI's function), the
    evaluation's runner and `episode_record`, and the simulated trials' policy: the same grasp."""
    import argparse

    from fsg_jax.eval import evaluate as ev
    from fsg_jax.eval.checkpoints import load_modules
    from fsg_jax.eval.runners import make_runner
    from fsg_jax.data.decode import query_view
    from fsg_jax.predict_cli import load_supports, predict_files, read_image, read_mask, support_pairs
    from fsg_jax.sim.policies import model_policy

    args = argparse.Namespace(rgb=inputs["rgb"], depth=inputs["depth"], support=inputs["support"], model="fsgnet",
                              checkpoint=[workdir], camk=inputs["camk"], overlay=None, json=None, size=None)
    cli = predict_files(args)["grasp"]

    rgb = read_image(inputs["rgb"], "query")
    depth = read_image(inputs["depth"], "depth", depth=True)
    k = inputs["K"]
    supports, masks = load_supports(inputs["support"], SIZE)
    view_rgb, view_depth, _ = query_view(rgb, depth, SIZE)
    models, variables, _ = load_modules([workdir])
    batch = {"query_rgb": view_rgb[None], "query_depth_mm": view_depth[None], "supports": supports[None],
             "support_masks": masks[None], "seeds": np.zeros((1, 5, 5, 2), np.int32)}  # prototype_fss: no seeds
    maps = {key: v[0] for key, v in make_runner("fsgnet", models, variables)(batch).items()}
    item = {"target_id": -1, "frame": 0, "query_depth_mm": view_depth, "fss_label": np.zeros((SIZE, SIZE), np.uint8)}
    frame = {"depth": depth, "camK": k, "rects": np.zeros((0, 7)), "object_ids": [], "object_pixels": []}
    spec = ev.EvalSpec(split="test", image_size=SIZE, asgnet_seeds=False)
    evaluated = ev.episode_record(0, item, maps, frame, spec)["grasp"]

    pairs = support_pairs(inputs["support"])
    frames_rgb = np.stack([read_image(p, "support") for p, _ in pairs])
    frames_mask = np.stack([read_mask(m) for _, m in pairs])
    policy = model_policy(workdir, "fsgnet", frame_width=None)
    sim = policy(rgb, depth.astype(np.float32), k, frames_rgb, frames_mask)

    assert (cli["x"], cli["y"], cli["theta_rad"], cli["width_px"]) == \
        (evaluated["x"], evaluated["y"], evaluated["theta"], evaluated["width_px"]) == \
        (sim.u, sim.v, sim.theta, sim.width_px)
    assert cli["score"] == evaluated["score"] == float(maps["score"][evaluated["v"], evaluated["u"]])
