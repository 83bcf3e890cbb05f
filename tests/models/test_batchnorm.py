"""fsg_jax.models.batchnorm and its CPU train-mode pass (fsg_jax.models.cpu.batchnorm): train-mode BatchNorm
equals torch's BatchNorm2d (output, gradients, running averages with the unbiased variance), eval mode
equals Flax's module bit for bit, and a whole UNet trained one step in train mode matches the PyTorch UNet's
gradients and running statistics."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax import models
from fsg_jax.models import cpu, torch_import
from fsg_jax.models.batchnorm import BatchNorm, batch_norm_train
from fsg_jax.models.cpu import batchnorm as cpu_batchnorm

torch = pytest.importorskip("torch")
from fsg_jax.testing import torch_reference as tr  # noqa: E402


def _case(shape, seed, offset=1.5):
    r = np.random.default_rng(seed)
    c = shape[-1]
    x = (r.standard_normal(shape) * r.uniform(0.5, 2.0, c) + offset).astype(np.float32)
    g = r.standard_normal(shape).astype(np.float32)
    scale = r.uniform(0.5, 1.5, c).astype(np.float32)
    bias = r.standard_normal(c).astype(np.float32)
    return x, g, scale, bias


def _torch_bn(x, g, scale, bias, momentum=0.1, eps=1e-5):
    """torch.nn.BatchNorm2d in train mode, running stats from (0, 1): (y, dx, dscale, dbias, mean, var)."""
    bn = torch.nn.BatchNorm2d(x.shape[-1], eps=eps, momentum=momentum)
    with torch.no_grad():
        bn.weight.copy_(torch.from_numpy(scale))
        bn.bias.copy_(torch.from_numpy(bias))
    xt = tr.nchw(x).requires_grad_()
    y = bn.train()(xt)
    y.backward(tr.nchw(g))
    return (tr.nhwc(y), tr.nhwc(xt.grad), bn.weight.grad.numpy(), bn.bias.grad.numpy(),
            bn.running_mean.numpy(), bn.running_var.numpy())


def _ours(x, g, scale, bias, norm=cpu.BatchNorm):
    module = norm(use_running_average=False)
    variables = module.init(jax.random.PRNGKey(0), jnp.asarray(x))

    def run(x, params):
        return module.apply({"params": params, "batch_stats": variables["batch_stats"]}, x,
                            mutable=["batch_stats"])

    (y, stats), vjp = jax.vjp(run, jnp.asarray(x), {"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)})
    dx, dp = vjp((jnp.asarray(g), jax.tree.map(jnp.zeros_like, stats)))
    return y, dx, dp["scale"], dp["bias"], stats["batch_stats"]["mean"], stats["batch_stats"]["var"]


# (2, 6, 5, 3): odd sizes; (4, 33, 31, 8) with the matmul-diagonal sums forced on (the path of large tensors
# with few channels); (3, 4, 4, 40): more channels than the diagonal path takes; (3, 1, 1, 4): n = 3
# (with n = 2 the output is +-1 whatever x is, and dx is 0).
@pytest.mark.parametrize("shape,diag", [((2, 6, 5, 3), False), ((4, 33, 31, 8), True), ((3, 4, 4, 40), False),
                                        ((3, 1, 1, 4), False)])
def test_train_mode_equals_torch_batchnorm2d(shape, diag, monkeypatch):
    monkeypatch.setattr(cpu_batchnorm, "DIAG_MIN_ELEMENTS", 1 if diag else 1 << 40)
    case = _case(shape, seed=sum(shape))
    want = _torch_bn(*case)
    got = _ours(*case)
    names = ("y", "dx", "dscale", "dbias", "running mean", "running var (unbiased)")
    for name, a, b in zip(names, got, want):
        err = tr.relative_l2(a, b)
        assert err < 1e-5, f"{name}: relative L2 error {err:.1e}"


@pytest.mark.parametrize("shape", [(2, 6, 5, 3), (3, 1, 1, 4)])
def test_plain_train_mode_equals_torch_batchnorm2d(shape):
    """The plain module (every backend but the CPU's lowering, by `models.build`)."""
    case = _case(shape, seed=sum(shape))
    want = _torch_bn(*case)
    got = _ours(*case, norm=BatchNorm)
    names = ("y", "dx", "dscale", "dbias", "running mean", "running var (unbiased)")
    for name, a, b in zip(names, got, want):
        err = tr.relative_l2(a, b)
        assert err < 1e-5, f"{name}: relative L2 error {err:.1e}"


@pytest.mark.parametrize("diag", [False, True])
def test_large_mean_accuracy_against_float64_and_flax(diag, monkeypatch):
    """A 4 x 128 x 128 x 16 tensor whose mean is 4x its std. The centred sums: at least as close to float64
    as Flax's BatchNorm. The matmul-diagonal sums (E[x²] - E[x]², as Flax's variance): within 1e-5."""
    monkeypatch.setattr(cpu_batchnorm, "DIAG_MIN_ELEMENTS", 1 if diag else 1 << 40)
    x, g, scale, bias = _case((4, 128, 128, 16), seed=5, offset=4.0)
    xd, gd = x.astype(np.float64), g.astype(np.float64)
    mean, var = xd.mean((0, 1, 2)), xd.var((0, 1, 2))
    rstd = 1.0 / np.sqrt(var + 1e-5)
    xhat = (xd - mean) * rstd
    sum_g, sum_gx = gd.sum((0, 1, 2)), (gd * xhat).sum((0, 1, 2))
    want = (xhat * scale + bias, scale * rstd * (gd - sum_g / xhat[..., 0].size - xhat * sum_gx / xhat[..., 0].size),
            sum_gx, sum_g)
    flax_bn = nn.BatchNorm(use_running_average=False, epsilon=1e-5)
    stats = flax_bn.init(jax.random.PRNGKey(0), jnp.asarray(x))["batch_stats"]
    run = lambda x, p: flax_bn.apply({"params": p, "batch_stats": stats}, x, mutable=["batch_stats"])[0]  # noqa: E731
    y, vjp = jax.vjp(run, jnp.asarray(x), {"scale": jnp.asarray(scale), "bias": jnp.asarray(bias)})
    dx, dp = vjp(jnp.asarray(g))
    theirs = (y, dx, dp["scale"], dp["bias"])
    ours = _ours(x, g, scale, bias)[:4]
    for name, a, b, w in zip(("y", "dx", "dscale", "dbias"), ours, theirs, want):
        err, flax_err = tr.relative_l2(a, w), tr.relative_l2(b, w)
        assert err < (1e-5 if diag else 1.2 * flax_err + 1e-7), f"{name}: {err:.1e} (Flax {flax_err:.1e})"


def test_variables_and_eval_mode_equal_flax_batchnorm():
    x = jnp.asarray(_case((2, 5, 7, 6), seed=1)[0])
    ours, theirs = BatchNorm(use_running_average=True), nn.BatchNorm(use_running_average=True, epsilon=1e-5)
    v_ours, v_theirs = ours.init(jax.random.PRNGKey(0), x), theirs.init(jax.random.PRNGKey(0), x)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), v_ours) == jax.tree.map(lambda a: (a.shape, a.dtype), v_theirs)
    r = np.random.default_rng(2)
    v = {"params": {"scale": r.uniform(0.5, 1.5, 6), "bias": r.standard_normal(6)},
         "batch_stats": {"mean": r.standard_normal(6), "var": r.uniform(0.5, 2.0, 6)}}
    v = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), v)
    np.testing.assert_array_equal(np.asarray(ours.apply(v, x)), np.asarray(theirs.apply(v, x)))
    y = BatchNorm(use_running_average=True, dtype=jnp.bfloat16).apply(v, x.astype(jnp.bfloat16))
    assert y.dtype == jnp.bfloat16  # a bfloat16 module: bfloat16 out, close to the float32 result
    assert tr.relative_l2(np.asarray(y, np.float32), np.asarray(theirs.apply(v, x))) < 1e-2


@pytest.mark.parametrize("train_fn", [batch_norm_train, cpu_batchnorm.fast_batch_norm_train])
def test_bfloat16_train_mode_close_to_float32(train_fn):
    x, g, scale, bias = _case((2, 9, 9, 5), seed=3)
    scale, bias = jnp.asarray(scale), jnp.asarray(bias)

    def value_and_dx(x, dtype):
        y, vjp = jax.vjp(lambda x: train_fn(x, scale, bias, dtype=dtype)[0], jnp.asarray(x, dtype))
        return y, vjp(jnp.asarray(g, dtype))[0]

    y32, dx32 = value_and_dx(x, jnp.float32)
    y16, dx16 = value_and_dx(x, jnp.bfloat16)
    assert y16.dtype == dx16.dtype == jnp.bfloat16
    assert tr.relative_l2(np.asarray(y16, np.float32), y32) < 1e-2
    assert tr.relative_l2(np.asarray(dx16, np.float32), dx32) < 2e-2


def test_unet_train_step_gradients_and_running_stats_equal_torch():
    """The Backbone UNet in train mode (internal size 35: 35, 17, 8, 4, 2 at the five levels; batch 4): the
    loss gradient of every parameter and the updated running mean / var equal PyTorch's train-mode forward +
    backward. (Flax's BatchNorm module gave running variances 0.3 % off here: the biased batch variance.)"""
    filters, size = (1, 2, 4, 8, 16, 32, 2), 35
    tm = tr.randomize_(tr.TorchBackbone(filters, internal_size=size), seed=4).train()
    variables = torch_import.convert("backbone", tr.state_dict_numpy(tm), filters=filters[1:-1],
                                     internal_size=size)
    module = models.build("backbone", filters=filters[1:-1], internal_size=size)
    r = np.random.default_rng(0)
    depth = r.uniform(1.0, 3.0, (4, 30, 30, 1)).astype(np.float32)
    w = r.standard_normal((4, 30, 30, 2)).astype(np.float32)

    def loss(params):
        out, new = module.apply({"params": params, "batch_stats": variables["batch_stats"]}, jnp.asarray(depth),
                                train=True, mutable=["batch_stats"])
        return (out * w).sum(), new["batch_stats"]

    (_, stats), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])
    (tm(tr.nchw(depth)) * tr.nchw(w)).sum().backward()
    sd = tr.state_dict_numpy(tm)
    sd.update({k: p.grad.numpy() for k, p in tm.named_parameters()})  # gradients in the params' places
    want = torch_import.convert("backbone", sd, filters=filters[1:-1], internal_size=size)
    for kind, got in (("params", grads), ("batch_stats", stats)):
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(want[kind])):
            err = tr.relative_l2(a, b)
            assert err < 1e-4, f"{kind}{jax.tree_util.keystr(path)}: relative L2 error {err:.1e}"
