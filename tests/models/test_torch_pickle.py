"""Every release layout of the anchors' weights, imported by `fsg-jax import-weights` with no override:
state dicts (plain, ``{'state_dict': ...}``, ``module.``-prefixed) and whole pickled ``nn.Module``s (zip and
legacy formats), for GG-CNN, GG-CNN2, GR-ConvNet, the FSG-Net heads and ASGNet / PFENet / SCL; and crafted
pickles, which are refused without running.

The pickled modules are our PyTorch references saved under the upstream class paths
(`torch_reference.save_as_upstream`); those paths exist in `sys.modules` only while saving, so the import
cannot use any class of the file. Per model one forward pass is checked against PyTorch's; every layout
must give bit-identical variables.
"""

import os
import pickle
import subprocess
import sys

import jax
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.cli import main
from fsg_jax.models import import_cli, torch_import, torch_pickle

torch = pytest.importorskip("torch")
from fsg_jax.testing import torch_fewshot as R  # noqa: E402
from fsg_jax.testing import torch_reference as tr  # noqa: E402

LAYOUTS = ("state_dict", "wrapped", "module_prefix", "pickled_zip", "pickled_legacy")


def write_layout(tm, layout: str, path, classes=None) -> None:
    sd = tm.state_dict()
    if layout == "state_dict":
        torch.save(sd, path)
    elif layout == "wrapped":
        torch.save({"state_dict": sd, "epoch": 7}, path)
    elif layout == "module_prefix":
        torch.save({f"module.{k}": v for k, v in sd.items()}, path)
    else:
        tr.save_as_upstream(tm, path, legacy=layout == "pickled_legacy", classes=classes)
        assert not {"inference", "models", "model"} & set(sys.modules)


def import_weights(name, pth, out, *extra) -> dict:
    assert main(["import-weights", "--name", name, "--pth", str(pth), "--out", str(out), *extra]) == 0
    return import_cli.load_variables(str(out))


def flat(tree) -> dict:
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def assert_same_variables(a, b):
    fa, fb = flat(a), flat(b)
    assert fa.keys() == fb.keys() and fa
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


# ---------------------------------------------------------------- the planar baselines and the FSG-Net heads
def _depth(seed, shape):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def _grasp_maps(tm, x):
    with torch.no_grad():
        return np.concatenate([tr.nhwc(t) for t in tm(tr.nchw(x))], -1)


CASES = {
    # name: (torch module, build overrides the weights cannot tell, PyTorch forward, JAX inputs)
    "grconvnet": (lambda: tr.TorchGRConvNet(4, 8, out=1, dropout=True, prob=0.1), {},
                  lambda tm, x: _grasp_maps(tm, x[0]), (_depth(1, (1, 32, 32, 4)),)),
    "ggcnn": (lambda: tr.TorchGGCNN(1), {}, lambda tm, x: _grasp_maps(tm, x[0]), (_depth(2, (1, 48, 48, 1)),)),
    "ggcnn2": (lambda: tr.TorchGGCNN2(1, "upsample"), {}, lambda tm, x: _grasp_maps(tm, x[0]),
               (_depth(3, (1, 32, 32, 1)),)),
    "ggcnn2_transpose": (lambda: tr.TorchGGCNN2(1, "transpose"), {}, lambda tm, x: _grasp_maps(tm, x[0]),
                         (_depth(4, (1, 32, 32, 1)),)),
    "backbone": (lambda: tr.TorchBackbone((1, 2, 4, 8, 16, 32, 2), internal_size=19), {"internal_size": 19},
                 lambda tm, x: tr.nhwc(tm(tr.nchw(x[0]))), (_depth(5, (1, 21, 21, 1)),)),
    "angle": (lambda: tr.TorchDepthLogitsHead((3, 2, 4, 8, 16, 32, 18)), {},
              lambda tm, x: tr.nhwc(tm(tr.nchw(np.concatenate(x, -1)))),
              (_depth(6, (1, 16, 16, 1)), _depth(7, (1, 16, 16, 2)))),
    "width": (lambda: tr.TorchDepthLogitsHead((3, 2, 4, 8, 16, 32, 16)), {},
              lambda tm, x: tr.nhwc(tm(tr.nchw(np.concatenate(x, -1)))),
              (_depth(8, (1, 16, 16, 1)), _depth(9, (1, 16, 16, 2)))),
    "quality": (lambda: tr.TorchQuality((4, 6, 8, 10), internal_size=19), {"internal_size": 19},
                lambda tm, x: tr.nhwc(tm(tr.nchw(x[0]), tr.nchw(x[1]))),
                (_depth(10, (1, 21, 21, 2)), _depth(11, (1, 21, 21, 2)))),
}
UPSTREAM_NAMES = {"width": {"TorchDepthLogitsHead": "model.backbone_pos_angle_width.WIDTH_HEAD"}}


def registry_name(case: str) -> str:
    return case.split("_")[0]


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """{case: (torch module, {layout: imported variables})}: every layout written and imported once (the
    legacy pickle through the `fsg-jax import-weights` command, the others through the same function)."""
    root = tmp_path_factory.mktemp("layouts")
    out = {}
    for i, (case, (make, extra, _, _)) in enumerate(CASES.items()):
        tm = tr.randomize_(make(), seed=20 + i)
        name = registry_name(case)
        got = {}
        for layout in LAYOUTS:
            pth = root / f"{case}_{layout}.pth"
            write_layout(tm, layout, pth, UPSTREAM_NAMES.get(case))
            if layout == "pickled_legacy":
                args = [a for k, v in extra.items() for a in ("--override", f"{k}={v!r}")]
                got[layout] = import_weights(name, pth, root / f"{case}_{layout}", *args)
            else:
                got[layout] = import_cli.import_file(name, str(pth), dict(extra))[0]
        out[case] = (tm, got)
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_every_layout_imports_with_no_override_and_matches_torch(case, imported):
    tm, got = imported[case]
    _, extra, torch_forward, inputs = CASES[case]
    for layout in LAYOUTS[1:]:
        assert_same_variables(got[layout], got["state_dict"])
    # the build the file describes (read from it, as import-weights did) runs PyTorch's forward pass
    sd = tr.state_dict_numpy(tm)
    module = models.build(registry_name(case), **torch_import.infer_overrides(registry_name(case), sd), **extra)
    out = module.apply(got["pickled_legacy"], *inputs, train=False)
    if isinstance(out, dict):
        out = np.concatenate([np.asarray(out[h]) for h in ("pos", "cos", "sin", "width")], -1)
    want = torch_forward(tm, inputs)
    assert out.shape == want.shape
    assert tr.relative_l2(out, want) < 1e-5


def test_overrides_read_from_the_weights():
    sd = tr.state_dict_numpy(tr.TorchGRConvNet(3, 16, out=2))
    assert torch_import.infer_overrides("grconvnet", sd) == {"in_channels": 3, "filters": 16, "num_classes": 2}
    assert torch_import.infer_overrides("ggcnn", tr.state_dict_numpy(tr.TorchGGCNN(4))) == {
        "in_channels": 4, "filters": (32, 16, 8, 8, 16, 32)}
    assert torch_import.infer_overrides("ggcnn2", tr.state_dict_numpy(tr.TorchGGCNN2(1, "transpose"))) == {
        "in_channels": 1, "decoder": "transpose", "filters": (16, 16, 32, 16), "l3_kernel": 5}
    assert torch_import.infer_overrides("backbone", tr.state_dict_numpy(tr.TorchBackbone())) == {
        "in_channels": 1, "filters": (8, 16, 32, 64, 128), "num_classes": 2}
    assert torch_import.infer_overrides("quality", tr.state_dict_numpy(tr.TorchQuality())) == {
        "filters": (8, 10, 12), "num_classes": 1}


def test_pickled_module_attributes_give_dropout_and_dilations(tmp_path):
    tm = tr.TorchGRConvNet(4, 8, dropout=True, prob=0.25)
    tr.save_as_upstream(tm, tmp_path / "g.pt", legacy=True)
    f = torch_pickle.read_torch_file(tmp_path / "g.pt")
    assert f.modules[""].class_name == "inference.models.grconvnet3.GenerativeResnet"
    assert f.modules["res1"].class_name == "inference.models.grconvnet3.ResidualBlock"
    assert f.modules["conv4"].attributes["output_padding"] == (1, 1)
    assert torch_import.infer_overrides("grconvnet", f.state_dict, f.modules) == {
        "in_channels": 4, "filters": 8, "num_classes": 1, "dropout": True, "dropout_prob": 0.25}
    tr.save_as_upstream(tr.TorchGGCNN2(1), tmp_path / "g2.pt")
    f2 = torch_pickle.read_torch_file(tmp_path / "g2.pt")
    assert torch_import.infer_overrides("ggcnn2", f2.state_dict, f2.modules)["dilations"] == (2, 4)


def test_pickled_data_parallel_wrapper(tmp_path):
    tm = tr.randomize_(tr.TorchGGCNN(1), seed=4)
    tr.save_as_upstream(torch.nn.DataParallel(tm), tmp_path / "dp.pt", legacy=True)
    f = torch_pickle.read_torch_file(tmp_path / "dp.pt")
    assert f.modules[""].class_name == "models.ggcnn.GGCNN"
    sd = tr.state_dict_numpy(tm)
    assert f.state_dict.keys() == sd.keys() and all(np.array_equal(f.state_dict[k], sd[k]) for k in sd)


def test_an_override_the_weights_contradict_is_one_line(tmp_path, capsys):
    tr.save_as_upstream(tr.TorchGRConvNet(4, 8), tmp_path / "g.pt")
    rc = main(["import-weights", "--name", "grconvnet", "--pth", str(tmp_path / "g.pt"), "--out",
               str(tmp_path / "o"), "--override", "filters=32"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert "g.pt" in err and "filters=32 but the weights have filters=8" in err
    assert not (tmp_path / "o").exists()
    # an override that agrees, or one the weights do not determine, is fine
    assert main(["import-weights", "--name", "grconvnet", "--pth", str(tmp_path / "g.pt"), "--out",
                 str(tmp_path / "o"), "--override", "filters=8", "--override", "dtype=bfloat16"]) == 0


def test_head_file_with_embedded_submodels_pickled(tmp_path):
    """A pickled POS_HEAD holds backbone_model and few_shot_model: each imports from the same file."""
    head = tr.randomize_(tr.TorchQuality((4, 6, 8, 10), internal_size=19), seed=1)
    head.backbone_model = tr.randomize_(tr.TorchBackbone((1, 2, 4, 8, 16, 32, 2), internal_size=19), seed=2)
    head.few_shot_model = tr.randomize_(tr.TorchPrototypeFSS(8), seed=3)
    pth = tmp_path / "pos_head"
    tr.save_as_upstream(head, pth, legacy=True,
                        classes={"TorchPrototypeFSS": "model.model_asgnet.asgnet_features.AsgnetModel"})
    q = import_weights("quality", pth, tmp_path / "q", "--override", "internal_size=19")
    np.testing.assert_array_equal(q["params"]["outc"]["conv"]["bias"], head.outc.conv.bias.detach().numpy())
    b = import_weights("backbone", pth, tmp_path / "b", "--override", "internal_size=19")
    want = torch_import.convert("backbone", tr.state_dict_numpy(head.backbone_model), internal_size=19,
                                filters=(2, 4, 8, 16, 32))
    assert_same_variables(b, want)


# ------------------------------------------------------------------------------------ ASGNet / PFENet / SCL
TINY_FS = {"layers": (1, 1, 1, 1), "width": 8, "stem_width": 8, "reduce_dim": 16}
FEW_SHOT_REFS = {"asgnet": lambda: R.ASGNetRef((1, 1, 1, 1), 8, 8, rd=16),
                 "pfenet": lambda: R.PFENetRef((1, 1, 1, 1), 8, 8, rd=16),
                 "scl": lambda: R.SCLRef((1, 1, 1, 1), 8, 8, rd=16)}


@pytest.mark.parametrize("name", list(FEW_SHOT_REFS))
def test_few_shot_layouts_import_with_no_override(name, tmp_path):
    """Bit-identical to `convert(name, state_dict, **TINY_FS)`, whose forward pass tests/models/test_fewshot.py
    checks against the same PyTorch references."""
    torch.manual_seed(0)
    ref = tr.randomize_(FEW_SHOT_REFS[name](), seed=5)
    sd = tr.state_dict_numpy(ref)
    assert torch_import.infer_overrides(name, sd) == TINY_FS
    want = torch_import.convert(name, sd, **TINY_FS)
    for layout in LAYOUTS:
        pth = tmp_path / f"{layout}.pth"
        write_layout(ref, layout, pth)
        got = (import_weights(name, pth, tmp_path / layout) if layout == "pickled_legacy"
               else import_cli.import_file(name, str(pth))[0])
        assert_same_variables(got, want)


# ------------------------------------------------------------------------------------------ crafted pickles
class _RunsCode:
    """Pickles as a call of `fn(arg)`: what a malicious checkpoint would do when unpickled."""

    def __init__(self, fn, arg):
        self.fn, self.arg = fn, arg

    def __reduce__(self):
        return (self.fn, (self.arg,))


def _crafted(kind: str, marker: str, path) -> str:
    """Write a crafted file; returns the global it abuses."""
    if kind == "plain_os_system":
        with open(path, "wb") as f:
            pickle.dump(_RunsCode(os.system, f"touch {marker}"), f, protocol=2)
        return f"{os.system.__module__}.system"
    code = _RunsCode(exec, f"open({marker!r}, 'w').write('ran')")
    if kind == "protocol4_module":  # STACK_GLOBAL opcodes: the global is named only through the stack
        with open(path, "wb") as f:
            pickle.dump({"conv1.weight": code}, f, protocol=4)
        return "builtins.exec"
    tm = tr.TorchGGCNN(1)
    tm.hook = code  # an attribute of the pickled module that runs code on unpickling
    tr.save_as_upstream(tm, path, legacy=kind == "module_legacy")
    return "builtins.exec"


@pytest.mark.parametrize("kind", ["plain_os_system", "module_zip", "module_legacy", "protocol4_module"])
def test_crafted_pickle_is_refused_without_running(kind, tmp_path, capsys):
    marker = str(tmp_path / "marker")
    pth = tmp_path / "evil.pth"
    abused = _crafted(kind, marker, pth)
    rc = main(["import-weights", "--name", "ggcnn", "--pth", str(pth), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert str(pth) in err and abused in err and "refusing" in err, err
    assert not os.path.exists(marker) and not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="refusing"):  # the reader itself, not only the command
        (torch_pickle.load_module_file if kind.startswith("module") else torch_pickle.read_torch_file)(pth)
    assert not os.path.exists(marker)


def test_pickled_module_read_needs_no_torch(tmp_path):
    pth = tmp_path / "g.pt"
    tm = tr.randomize_(tr.TorchGRConvNet(4, 8), seed=1)
    tr.save_as_upstream(tm, pth, legacy=True)
    want = float(tm.conv6.weight.detach().double().sum())
    code = ("import sys; sys.modules['torch'] = None\n"
            "from fsg_jax.models import torch_pickle as tp\n"
            f"sd, _ = tp.module_tree(tp.load_module_file({str(pth)!r}))\n"
            "print(len(sd), float(sd['conv6.weight'].astype('float64').sum()), 'inference' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == str(len(tm.state_dict())) and float(out[1]) == pytest.approx(want, rel=1e-12)
    assert out[2] == "False"


def test_malformed_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pth") as err:
        torch_pickle.read_torch_file(bad)
    assert "\n" not in str(err.value)
    tr.save_as_upstream(tr.TorchGGCNN(1), tmp_path / "g.pt", legacy=True)
    data = (tmp_path / "g.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) - 100])
    with pytest.raises(ValueError, match="cut.pt") as err:
        torch_pickle.read_torch_file(tmp_path / "cut.pt")
    assert "\n" not in str(err.value)
