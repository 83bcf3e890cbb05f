"""Weight import: transposed-conv kernels, round trips through .pth files and orbax, error messages, the
released files' quirks (embedded backbone_model.* / few_shot_model.*, module. prefixes, {'state_dict'})."""

import argparse

import jax
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.models import import_cli, torch_import, torch_pickle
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
    sd = torch_pickle.read_torch_file(path).state_dict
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


def test_read_torch_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        torch_pickle.read_torch_file(tmp_path / "missing.pth").state_dict
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pth"):
        torch_pickle.read_torch_file(bad).state_dict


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


# ----------------------------------------------------------------- few-shot files: ASGNet, resnet50_v2.pth
TINY_FS = {"layers": (1, 1, 1, 1), "width": 8, "stem_width": 8}
TINY_OVERRIDES = ["--override", "layers=(1,1,1,1)", "--override", "width=8", "--override", "stem_width=8"]


@pytest.fixture(scope="module")
def asgnet_ref():
    from fsg_jax.testing import torch_fewshot as R

    torch.manual_seed(0)
    return tr.randomize_(R.ASGNetRef(TINY_FS["layers"], 8, 8, rd=16), seed=11)


def _import_weights(argv) -> int:
    parser = argparse.ArgumentParser()
    import_cli.add_arguments(parser)
    return import_cli.run(parser.parse_args(argv))


def _flat(tree):
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree)}


def test_convert_state_dict_fills_an_eval_shape_template_with_typed_arrays(asgnet_ref):
    module = models.build("asgnet", **TINY_FS, reduce_dim=16)
    template, _ = torch_import.template("asgnet", module)  # jax.eval_shape: ShapeDtypeStruct leaves
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(template))
    v = torch_import.convert_state_dict(template, asgnet_ref.state_dict())
    for (path, leaf), want in zip(jax.tree_util.tree_leaves_with_path(v), jax.tree_util.tree_leaves(template)):
        assert isinstance(leaf, np.ndarray) and leaf.dtype == want.dtype != object, path
        assert leaf.shape == want.shape, path
    np.testing.assert_array_equal(v["params"]["layer0.0"]["kernel"],
                                  asgnet_ref.layer0[0].weight.detach().numpy().transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(v["batch_stats"]["layer1"]["0"]["bn1"]["var"],
                                  asgnet_ref.layer1[0].bn1.running_var.numpy())
    # a template leaf's dtype is kept (bfloat16 here), never an object array
    half = {"params": {"down_conv.0": {"kernel": jax.ShapeDtypeStruct((1, 1, 192, 16), jax.numpy.bfloat16)}}}
    out = torch_import.convert_state_dict(half, {"down_conv.0.weight": asgnet_ref.down_conv[0].weight}, strict=False)
    assert out["params"]["down_conv.0"]["kernel"].dtype == jax.numpy.bfloat16


def test_import_weights_asgnet_with_wrapper_and_module_prefix(tmp_path, asgnet_ref):
    pth = tmp_path / "asgnet.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in asgnet_ref.state_dict().items()}, "epoch": 50}, pth)
    out = tmp_path / "asgnet_ck"
    assert _import_weights(["--name", "asgnet", "--pth", str(pth), "--out", str(out), *TINY_OVERRIDES,
                            "--override", "reduce_dim=16"]) == 0
    restored = import_cli.load_variables(str(out))
    want = torch_import.convert("asgnet", tr.state_dict_numpy(asgnet_ref), **TINY_FS, reduce_dim=16)
    got, want = _flat(restored), _flat(want)
    assert got.keys() == want.keys() and len(got) > 50
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    assert "0" in restored["params"]["layer4"] and "corr_conv.3.0" in restored["params"]


def test_asgnet_mismatch_names_the_first_key_then_a_few_lines(asgnet_ref):
    sd = tr.state_dict_numpy(asgnet_ref)
    del sd["layer2.0.conv2.weight"], sd["cls.3.bias"]
    sd["aux_head.weight"] = np.zeros(3, np.float32)
    with pytest.raises(torch_import.KeyMismatch) as err:
        torch_import.convert("asgnet", sd, **TINY_FS, reduce_dim=32)  # every FEM conv is the wrong size
    lines = str(err.value).splitlines()
    assert lines[0].startswith("state_dict does not match asgnet (ASGNet): missing key: ")
    problems = err.value.problems  # every one is kept on the exception, the message shows a few
    assert len(lines) == torch_import.MAX_PROBLEM_LINES + 1 and lines[-1] == f"  ... and {len(problems) - 5} more"
    assert {"missing key: layer2.0.conv2.weight", "missing key: cls.3.bias", "unexpected key: aux_head.weight",
            "shape mismatch: down_conv.0.weight: checkpoint (1, 1, 192, 16) vs model (1, 1, 192, 32)"} <= set(problems)
    fem = [k for k in sd if k.startswith(("corr_conv", "beta_conv", "alpha_conv", "res1", "res2", "inner_cls"))
           and k.endswith("weight")]
    assert all(any(p.startswith(f"shape mismatch: {k}:") for p in problems) for k in fem), problems


def test_import_weights_resnet50_v2_and_trunk_only_from_pspnet_keys(tmp_path, asgnet_ref):
    from fsg_jax.testing.torch_fewshot import pspnet_state_dict

    psp = pspnet_state_dict(asgnet_ref)
    assert "conv1.weight" in psp and "fc.weight" in psp and not any(k.startswith("layer0") for k in psp)
    pth = tmp_path / "resnet50_v2.pth"
    torch.save({f"module.{k}": v for k, v in psp.items()}, pth)
    assert _import_weights(["--name", "resnet50_v2", "--pth", str(pth), "--out", str(tmp_path / "r"),
                            *TINY_OVERRIDES]) == 0
    r = import_cli.load_variables(str(tmp_path / "r"))
    np.testing.assert_array_equal(r["params"]["conv1"]["kernel"], psp["conv1.weight"].numpy().transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(r["batch_stats"]["bn3"]["mean"], psp["bn3.running_mean"].numpy())
    # the same file initialises a few-shot model's trunk (layer0.N names), and so does a full checkpoint
    assert _import_weights(["--name", "asgnet", "--trunk-only", "--pth", str(pth), "--out", str(tmp_path / "t"),
                            *TINY_OVERRIDES, "--override", "reduce_dim=16"]) == 0
    t = import_cli.load_variables(str(tmp_path / "t"))
    assert set(t["params"]) == {"layer0.0", "layer0.1", "layer0.3", "layer0.4", "layer0.6", "layer0.7",
                                "layer1", "layer2", "layer3", "layer4"}
    full = torch_import.convert("asgnet", tr.state_dict_numpy(asgnet_ref), **TINY_FS, reduce_dim=16)
    from_full = torch_import.convert("asgnet", tr.state_dict_numpy(asgnet_ref), trunk_only=True, **TINY_FS,
                                     reduce_dim=16)
    got, want, want2 = _flat(t), _flat(from_full), _flat(full)
    assert got.keys() == want.keys()
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        np.testing.assert_array_equal(got[key], want2[key], err_msg=key)  # same keys as the full model's
    with pytest.raises(ValueError, match="trunk_only applies"):
        torch_import.convert("angle", {}, trunk_only=True)


def test_import_weights_resnet101_v2_trunk_reads_its_depth(tmp_path):
    """PSPNet's resnet101_v2.pth layout (deep stem conv1..bn3, layers of 3, 4, 23, 3 blocks, fc.*), at a tiny
    width: the trunk-only import reads the depth and widths from the file, no override needed."""
    from fsg_jax.testing import torch_fewshot as R

    torch.manual_seed(0)
    ref = tr.randomize_(R.ASGNetRef((3, 4, 23, 3), 8, 8, rd=16), seed=5)
    psp = R.pspnet_state_dict(ref, fc_classes=1000)
    assert "layer3.22.conv3.weight" in psp and "layer3.23.conv1.weight" not in psp and "fc.weight" in psp
    pth = tmp_path / "resnet101_v2.pth"
    torch.save(psp, pth)
    assert torch_import.infer_overrides("asgnet", psp, trunk_only=True) == {"layers": (3, 4, 23, 3), "width": 8, "stem_width": 8}
    assert _import_weights(["--name", "asgnet", "--trunk-only", "--pth", str(pth), "--out", str(tmp_path / "t")]) == 0
    t = import_cli.load_variables(str(tmp_path / "t"))
    assert sorted(t["params"]["layer3"], key=int) == [str(i) for i in range(23)]
    np.testing.assert_array_equal(t["params"]["layer3"]["22"]["conv3"]["kernel"],
                                  psp["layer3.22.conv3.weight"].numpy().transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(t["batch_stats"]["layer0.1"]["mean"], psp["bn1.running_mean"].numpy())
    # the same file as the registry's resnet50_v2 trunk (the depth read from it too)
    assert _import_weights(["--name", "resnet50_v2", "--pth", str(pth), "--out", str(tmp_path / "r")]) == 0
    r = import_cli.load_variables(str(tmp_path / "r"))
    np.testing.assert_array_equal(r["params"]["conv3"]["kernel"], psp["conv3.weight"].numpy().transpose(2, 3, 1, 0))
