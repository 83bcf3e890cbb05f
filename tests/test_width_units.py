"""Units travel with the weights: a Width head in upstream's released layout (16 bins of 10 px of image opening,
>= 150 px in bin 15), hand-built in its PyTorch key layout with weights that force bin 7, is recorded as 'px'
by the import and decodes to 75 px = 75 px x z / fx of opening through the `Predictor`, the tables'
evaluation, `fsg-jax import-weights` + `load_predictor` and `fsg-jax predict`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.cli import main
from fsg_jax.data.episodes import InMemoryDataset
from fsg_jax.eval import evaluate as ev
from fsg_jax.eval import runners
from fsg_jax.eval.checkpoints import load_modules, load_predictor
from fsg_jax.inference import Predictor, plain_program
from fsg_jax.models import import_cli, torch_import
from fsg_jax.models.variables import module_variables, with_module
from fsg_jax.testing.frames import two_object_frame
from fsg_jax.testing.random_variables import as_state_dict, random_like

S, FX, Z_MM, BIN = 64, 500.0, 800, 7  # frame = model view (scale 1); every pixel 0.8 m away
WANT_PX = 10 * BIN + 5  # the bin's centre: 75 px
WANT_MM = WANT_PX * (Z_MM / 1000) / FX * 1000  # 120 mm; read as mm (our unit) bin 7 would be 75 mm = 46.9 px
F = (2, 4, 8, 16, 32)
SECTION = dict(fss_name="prototype_fss", fss={"filters": 8}, backbone={"filters": F, "internal_size": 27},
               angle={"filters": F}, width={"filters": F}, quality={"internal_size": 27})
K = np.array([[FX, 0, S / 2], [0, FX, S / 2], [0, 0, 1]])


def frame(i: int) -> dict:
    return two_object_frame(i, S, FX, Z_MM)


@pytest.fixture(scope="module")
def released():
    """(variables of the other four modules, upstream's Width state dict: 16 classes, its output layer
    forcing bin BIN, with the embedded `backbone_model.*` copy the released files carry)."""
    template, _ = torch_import.template("fsgnet", models.build("fsgnet", **SECTION))
    variables = random_like(template, seed=0)
    width_template, _ = torch_import.template("width", models.build("width", filters=F, num_classes=16))
    sd = as_state_dict(random_like(width_template, seed=1))
    sd["outc.conv.weight"][:] = 0.0
    sd["outc.conv.bias"][:] = 0.0
    sd["outc.conv.bias"][BIN] = 5.0
    sd.update(as_state_dict(module_variables(variables, "backbone"), "backbone_model."))
    return variables, sd


def _episode_inputs():
    f = frame(1)
    masks = np.stack([frame(i)["label"] == 2 for i in (0, 2)]).astype(np.uint8)
    supports = np.stack([frame(i)["rgb"] for i in (0, 2)])
    return f, supports, masks


def _grasp_widths(g) -> tuple[float, float]:
    return float(np.squeeze(g["width_px"])), float(np.squeeze(g["width_mm"]))


def test_released_width_head_decodes_in_px_through_predictor_and_tables(released):
    variables, sd = released
    inferred = torch_import.infer_overrides("width", sd)
    assert inferred["unit"] == "px" and inferred["num_classes"] == 16
    mods = {m: models.build_module(SECTION, m) for m in ("fss", "backbone", "angle", "quality")}
    mods["width"] = models.build("width", **inferred)
    both = with_module(variables, "width", torch_import.convert("width", sd))
    predictor = Predictor(mods, both, kind="fsgnet", image_size=S, program=plain_program)
    f, supports, masks = _episode_inputs()
    g, maps = predictor.grasp(f["rgb"], f["depth"], supports, masks, K)
    assert "width_mm" not in maps and np.all(maps["width_px"] == WANT_PX)
    assert _grasp_widths(g) == pytest.approx((WANT_PX, WANT_MM))
    # the tables' path: the evaluation's runner and decoder, scored with the px opening
    ds = InMemoryDataset({"test_similar": [frame(i) for i in range(3)]}, min_class_pixels=100)
    spec = ev.EvalSpec(split="test_similar", episodes=2, image_size=S, shots=2, batch_size=1, classes=(1,),
                       asgnet_seeds=False)
    summary = ev.evaluate(ds, runners.make_runner("fsgnet", mods, both), spec, progress=False)
    for r in summary["records"]:
        assert _grasp_widths(r["grasp"]) == pytest.approx((WANT_PX, WANT_MM))


def test_import_weights_records_px_and_predict_decodes_it(released, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    variables, sd = released
    pth = tmp_path / "width_head.pt"
    torch.save({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sd.items()}, pth)
    assert main(["import-weights", "--name", "width", "--pth", str(pth), "--out", str(tmp_path / "width")]) == 0
    assert import_cli.read_meta(str(tmp_path / "width"))["model"]["unit"] == "px"
    # our other four modules in a work dir (no unit recorded: the Width head there would be in mm)
    from fsg_jax.train import checkpoint as ckpt

    wd = tmp_path / "fsgnet"
    others = {c: {m: t[m] for m in t if m != "width"} for c, t in variables.items()}
    mngr = ckpt.manager(str(wd / "best"), 1, items=("params", "meta"))
    ckpt.save(mngr, 0, others, {"step": 0, "stage": "export", "model": SECTION})
    mngr.close()
    (wd / "config.json").write_text(json.dumps({"data": {"image_size": S}, "model": SECTION}))
    mods, _, _ = load_modules([str(wd), str(tmp_path / "width")])
    assert mods["width"].unit == "px" and mods["width"].num_classes == 16
    predictor = load_predictor([str(wd), str(tmp_path / "width")])
    f, supports, masks = _episode_inputs()
    g, _ = predictor.grasp(f["rgb"], f["depth"], supports, masks, K)
    assert _grasp_widths(g) == pytest.approx((WANT_PX, WANT_MM))
    # fsg-jax predict with the work dir and the imported head
    sup = tmp_path / "support"
    sup.mkdir()
    for k in range(2):
        cv2.imwrite(str(sup / f"s{k}.png"), cv2.cvtColor(supports[k], cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(sup / f"s{k}_mask.png"), masks[k] * 255)
    cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(f["rgb"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(tmp_path / "d.png"), f["depth"])
    np.save(tmp_path / "K.npy", K)
    capsys.readouterr()
    assert main(["predict", "--rgb", str(tmp_path / "q.png"), "--depth", str(tmp_path / "d.png"), "--support",
                 str(sup), "--camk", str(tmp_path / "K.npy"), "--checkpoint", str(wd), str(tmp_path / "width"),
                 "--json", str(tmp_path / "out.json")]) == 0
    out = json.loads((tmp_path / "out.json").read_text())
    assert (out["grasp"]["width_px"], out["grasp"]["width_mm"]) == pytest.approx((WANT_PX, WANT_MM))
