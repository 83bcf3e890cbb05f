"""Weight import: transposed-conv kernels, round trips through .pth files and orbax, error messages, the
released files' quirks (embedded backbone_model.* / few_shot_model.*, module. prefixes, {'state_dict'})."""

import argparse

import jax
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.models import import_cli, torch_import
from fsg_jax.models.conv_transpose import ConvTranspose2d

torch = pytest.importorskip("torch")
from fsg_jax.testing import torch_reference as tr  # noqa: E402


@pytest.mark.parametrize("k,s,p,op", [(3, 2, 1, 1), (4, 2, 2, 1), (9, 3, 3, 1), (9, 1, 4, 0), (2, 2, 0, 0)])
def test_conv_transpose_kernel_matches_torch(k, s, p, op):
    tm = torch.nn.ConvTranspose2d(3, 5, k, stride=s, padding=p, output_padding=op)
    x = np.random.default_rng(k + s).normal(size=(1, 11, 11, 3)).astype(np.float32)
    m = ConvTranspose2d(5, k, s, p, op)
    v = {"params": {"kernel": torch_import.conv_transpose_kernel(tm.weight.detach().numpy()),
                    "bias": tm.bias.detach().numpy()}}
    with torch.no_grad():
        want = tr.nhwc(tm(tr.nchw(x)))
    got = m.apply(v, x)
    assert got.shape == want.shape
    assert tr.relative_l2(got, want) < 1e-5


@pytest.fixture(scope="module")
def backbone_case():
    tm = tr.randomize_(tr.TorchBackbone(internal_size=19), seed=3)
    depth = np.random.default_rng(0).normal(size=(1, 21, 21, 1)).astype(np.float32)
    with torch.no_grad():
        want = tr.nhwc(tm(tr.nchw(depth)))
    module = models.build("backbone", internal_size=19)
    run = jax.jit(lambda v, d: module.apply(v, d, train=False))
    return tm, depth, want, run


def test_pth_round_trip_with_state_dict_wrapper_and_module_prefix(tmp_path, backbone_case):
    tm, depth, want, run = backbone_case
    path = tmp_path / "asgnet_style.pth"
    # DataParallel-style keys inside {'state_dict': ...}, num_batches_tracked buffers included.
    torch.save({"state_dict": {f"module.{k}": v for k, v in tm.state_dict().items()}, "epoch": 3}, path)
    sd = torch_import.load_torch_checkpoint(path)
    assert "inc.double_conv.1.num_batches_tracked" in sd and not any(k.startswith("module.") for k in sd)
    variables = torch_import.convert("backbone", sd, internal_size=19)
    assert tr.relative_l2(run(variables, depth), want) < 1e-5


def test_head_checkpoint_with_embedded_submodels(backbone_case):
    tm, depth, want, run = backbone_case
    head = tr.randomize_(tr.TorchQuality(internal_size=19), seed=4)
    fss = tr.randomize_(tr.TorchPrototypeFSS(8), seed=5)
    # What upstream's POS_HEAD state_dict holds: its own keys + backbone_model.* + few_shot_model.*.
    released = dict(tr.state_dict_numpy(head))
    released.update({f"backbone_model.{k}": v for k, v in tr.state_dict_numpy(tm).items()})
    released.update({f"few_shot_model.{k}": v for k, v in tr.state_dict_numpy(fss).items()})
    q = torch_import.convert("quality", released, internal_size=19)  # embedded copies are ignored
    np.testing.assert_array_equal(q["params"]["outc"]["conv"]["bias"], head.outc.conv.bias.detach().numpy())
    # ... and each embedded model can be imported from the same file.
    b = torch_import.convert("backbone", torch_import.strip_prefix(released, "backbone_model."), internal_size=19)
    assert tr.relative_l2(run(b, depth), want) < 1e-5
    only_backbone = {k: v for k, v in released.items() if k.startswith("backbone_model.")}
    b2 = torch_import.convert("backbone", only_backbone, internal_size=19)  # prefix stripped automatically
    assert tr.relative_l2(run(b2, depth), want) < 1e-5
    f = torch_import.convert("prototype_fss", released, filters=8)  # few_shot_model.* selected
    np.testing.assert_array_equal(f["params"]["cls"]["bias"], fss.cls.bias.detach().numpy())


def test_mismatch_lists_every_offending_key():
    sd = tr.state_dict_numpy(tr.TorchGGCNN(1))
    del sd["conv1.weight"], sd["width_output.bias"]
    sd["extra.weight"] = np.zeros(3, np.float32)
    sd["conv2.bias"] = np.zeros(7, np.float32)
    with pytest.raises(ValueError) as err:
        torch_import.convert("ggcnn", sd)
    msg = str(err.value)
    for line in ("missing key: conv1.weight", "missing key: width_output.bias", "unexpected key: extra.weight",
                 "shape mismatch: conv2.bias: checkpoint (7,) vs model (16,)"):
        assert line in msg, msg
    assert msg.startswith("state_dict does not match ggcnn (GGCNN):")


def test_load_torch_checkpoint_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        torch_import.load_torch_checkpoint(tmp_path / "missing.pth")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pth"):
        torch_import.load_torch_checkpoint(bad)


def test_unknown_name_and_override_are_clear_errors():
    with pytest.raises(ValueError, match="unknown model name 'resnet18'"):
        models.build("resnet18")
    with pytest.raises(ValueError, match="has no field"):
        models.build("angle", n_bins=3)


def test_import_weights_command_writes_orbax_checkpoint(tmp_path):
    tm = tr.randomize_(tr.TorchGGCNN2(1, "transpose"), seed=9)
    pth = tmp_path / "ggcnn2.pt"
    torch.save(tm.state_dict(), pth)
    parser = argparse.ArgumentParser()
    import_cli.add_arguments(parser)
    args = parser.parse_args(["--name", "ggcnn2", "--pth", str(pth), "--out", str(tmp_path / "ck"),
                              "--override", "decoder=transpose"])
    assert import_cli.run(args) == 0
    restored = import_cli.load_variables(str(tmp_path / "ck"))
    np.testing.assert_array_equal(restored["params"]["features.14"]["kernel"],
                                  torch_import.conv_transpose_kernel(tm.features[14].weight.detach().numpy()))
    assert restored["batch_stats"] == {}
    with pytest.raises(ValueError, match="exists"):
        import_cli.run(args)
    assert import_cli.parse_overrides(["num_classes=16", "dtype=bfloat16", "filters=(1,2)"]) == {
        "num_classes": 16, "dtype": "bfloat16", "filters": (1, 2)}
