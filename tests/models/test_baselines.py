"""GG-CNN, GG-CNN2, GR-ConvNet: parameter counts, output sizes and PyTorch parity (exact transposed-conv
padding / output_padding; random weights and BN statistics, eval mode)."""

import jax
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.models import torch_import
from fsg_jax.models.conv_transpose import conv_transpose_output_size
from fsg_jax.models.ggcnn import HEAD_NAMES, normalize_depth_ggcnn

torch = pytest.importorskip("torch")
from fsg_jax.testing import torch_reference as tr  # noqa: E402


@pytest.mark.parametrize("name,expected,overrides", [
    ("ggcnn", 62_420, {}), ("ggcnn2", 66_676, {}), ("ggcnn2", 66_676, {"decoder": "transpose"}),
    ("grconvnet", 1_900_900, {})])
def test_parameter_counts_match_upstream(name, expected, overrides):
    variables, _ = torch_import.template(name, models.build(name, **overrides))
    assert sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"])) == expected


@pytest.mark.parametrize("name,size,out", [("ggcnn", 300, 300), ("ggcnn", 224, 228), ("ggcnn2", 300, 300),
                                           ("grconvnet", 224, 224), ("grconvnet", 300, 300)])
def test_output_sizes_as_upstream(name, size, out):
    m = models.build(name)
    x = jax.ShapeDtypeStruct((1, size, size, m.in_channels), np.float32)
    v = jax.eval_shape(m.init, jax.random.PRNGKey(0), x)
    assert jax.eval_shape(m.apply, v, x)["pos"].shape == (1, out, out, 1)


def test_conv_transpose_output_size_formula():
    assert conv_transpose_output_size(25, 3, 2, 1, 1) == 50
    assert conv_transpose_output_size(100, 9, 3, 3, 1) == 301
    assert conv_transpose_output_size(56, 4, 2, 1, 1) == 113


@pytest.mark.parametrize("name,tmodule,size,overrides", [
    ("ggcnn", lambda: tr.TorchGGCNN(1), 61, {}),
    ("ggcnn2", lambda: tr.TorchGGCNN2(1), 38, {}),   # not divisible by 4: floor pooling, output 36
    ("ggcnn2", lambda: tr.TorchGGCNN2(1, "transpose"), 36, {"decoder": "transpose"}),
    ("grconvnet", lambda: tr.TorchGRConvNet(4), 33, {}),
])
def test_pytorch_parity(name, tmodule, size, overrides):
    tm = tr.randomize_(tmodule(), seed=7)
    module = models.build(name, **overrides)
    x = np.random.default_rng(0).normal(size=(2, size, size, module.in_channels)).astype(np.float32)
    variables = torch_import.convert(name, tr.state_dict_numpy(tm), **overrides)
    got = jax.jit(lambda v, a: module.apply(v, a, train=False))(variables, x)
    with torch.no_grad():
        want = tm(tr.nchw(x))
    for head, w in zip(HEAD_NAMES, want):
        w = tr.nhwc(w)
        assert got[head].shape == w.shape
        err = tr.relative_l2(got[head], w)
        assert err < 1e-4, f"{name}/{head}: relative L2 error {err:.2e}"


def test_ggcnn_depth_normalisation():
    depth_mm = np.array([[[1000.0, 3000.0], [500.0, 500.0]]])
    got = np.asarray(normalize_depth_ggcnn(depth_mm))
    # mean 1.25 m -> [-0.25, 1.75 -> 1 (clipped)], [-0.75, -0.75]
    np.testing.assert_allclose(got, [[[-0.25, 1.0], [-0.75, -0.75]]], atol=1e-6)
