"""Losses against hand-computed values and PyTorch (when installed)."""

import numpy as np
import pytest

jnp = pytest.importorskip("jax.numpy")

from fsg_jax.train import losses  # noqa: E402


def _rand(seed, *shape):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def _angle_case(seed):
    """(logits (2, 5, 6, 18), labels, grasp mask, upstream angle weights)."""
    r = np.random.default_rng(seed)
    return _rand(seed, 2, 5, 6, 18), r.integers(0, 18, (2, 5, 6)), r.random((2, 5, 6)) < 0.4, losses.UPSTREAM_ANGLE_WEIGHTS


def test_weighted_ce_hand_computed():
    logits = np.log(np.array([[[0.5, 0.25, 0.25], [0.1, 0.8, 0.1]]], np.float32))  # (1, 2, 3)
    labels = np.array([[0, 1]])
    w = (2.0, 1.0, 1.0)
    expected = (2 * -np.log(0.5) + 1 * -np.log(0.8)) / 3.0  # sum w_y nll / sum w_y
    assert np.isclose(losses.weighted_cross_entropy(logits, labels, w), expected, rtol=1e-6)
    # ignore 255 and an explicit mask
    assert np.isclose(losses.weighted_cross_entropy(logits, np.array([[0, 255]]), w), -np.log(0.5), rtol=1e-6)
    assert np.isclose(losses.weighted_cross_entropy(logits, labels, w, mask=np.array([[False, True]])),
                      -np.log(0.8), rtol=1e-6)
    # nothing counted -> 0, not NaN
    assert losses.weighted_cross_entropy(logits, labels, w, mask=np.zeros((1, 2), bool)) == 0.0


def test_against_torch():
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    logits, labels, grasp, w = _angle_case(0)
    t_logits = torch.from_numpy(logits).permute(0, 3, 1, 2)
    # upstream: every pixel, background = bin 9
    up_labels = np.where(grasp, labels, 9)
    ref = F.cross_entropy(t_logits, torch.from_numpy(up_labels), weight=torch.tensor(w))
    got = losses.bins_loss(logits, labels, grasp, w, background_bin=9)
    assert np.isclose(got, ref.item(), rtol=1e-5)
    # default: grasp pixels only == torch with ignore_index on the background
    ign = np.where(grasp, labels, -100)
    ref = F.cross_entropy(t_logits, torch.from_numpy(ign), weight=torch.tensor(w), ignore_index=-100)
    assert np.isclose(losses.bins_loss(logits, labels, grasp, w), ref.item(), rtol=1e-5)
    # fss: ignore 255, aux mean
    l2 = _rand(3, 2, 5, 6, 2)
    aux = [_rand(4 + i, 2, 5, 6, 2) for i in range(4)]
    lab = np.random.default_rng(9).choice([0, 1, 255], (2, 5, 6))
    tl = lambda a: torch.from_numpy(a).permute(0, 3, 1, 2)  # noqa: E731
    tlab = torch.from_numpy(lab)
    ref = F.cross_entropy(tl(l2), tlab, ignore_index=255) + 0.5 * sum(
        F.cross_entropy(tl(a), tlab, ignore_index=255) for a in aux) / 4
    got, _ = losses.fss_loss(l2, lab, aux, aux_weight=0.5)
    assert np.isclose(got, ref.item(), rtol=1e-5)
    # backbone: unweighted 2-class CE on owner > 0
    ref = F.cross_entropy(tl(l2), torch.from_numpy(grasp.astype(np.int64)))
    assert np.isclose(losses.backbone_loss(l2, grasp.astype(np.uint8)), ref.item(), rtol=1e-5)
    # quality: smooth L1 beta 1
    q, t = _rand(5, 2, 5, 6, 1) * 2, np.random.default_rng(6).random((2, 5, 6)).astype(np.float32)
    ref = F.smooth_l1_loss(torch.from_numpy(q[..., 0]), torch.from_numpy(t), beta=1.0)
    assert np.isclose(losses.quality_loss(q, t), ref.item(), rtol=1e-5)


def test_ce_gradient_equals_torch():
    """The CE's gradient (the label's log-probability is picked by a one-hot select, whose gradient is a
    select) equals torch autograd's, weighted, masked and with ignored labels."""
    torch = pytest.importorskip("torch")
    import jax

    F = torch.nn.functional
    logits, labels, grasp, w = _angle_case(10)
    tl = torch.from_numpy(logits).permute(0, 3, 1, 2).requires_grad_(True)
    F.cross_entropy(tl, torch.from_numpy(np.where(grasp, labels, -100)), weight=torch.tensor(w),
                    ignore_index=-100).backward()
    got = jax.grad(lambda x: losses.bins_loss(x, labels, grasp, w))(jnp.asarray(logits))
    np.testing.assert_allclose(np.asarray(got), tl.grad.permute(0, 2, 3, 1).numpy(), rtol=1e-5, atol=1e-7)
    lab = np.random.default_rng(13).choice([0, 1, 255], (2, 5, 6))
    l2 = _rand(14, 2, 5, 6, 2)
    t2 = torch.from_numpy(l2).permute(0, 3, 1, 2).requires_grad_(True)
    F.cross_entropy(t2, torch.from_numpy(lab), ignore_index=255).backward()
    got = jax.grad(lambda x: losses.weighted_cross_entropy(x, lab))(jnp.asarray(l2))
    np.testing.assert_allclose(np.asarray(got), t2.grad.permute(0, 2, 3, 1).numpy(), rtol=1e-5, atol=1e-7)


def test_quality_hand_computed():
    pred = np.array([0.0, 0.5, 3.0], np.float32)
    target = np.zeros(3, np.float32)
    assert np.isclose(losses.quality_loss(pred, target), (0 + 0.125 + 2.5) / 3)


def test_quality_pos_weight_hand_computed():
    pred = np.array([0.0, 0.5, 3.0], np.float32)
    target = np.array([0.0, 1.0, 0.5], np.float32)
    err = np.array([0.0, 0.125, 2.0])  # huber(d=1): 0.5 d^2 below 1, |d| - 0.5 above
    w = 1 + 4 * target
    assert np.isclose(losses.quality_loss(pred, target, pos_weight=4.0), (w * err).sum() / w.sum(), rtol=1e-6)
    assert np.isclose(losses.quality_loss(pred, target, pos_weight=None), err.mean(), rtol=1e-6)


def test_quality_ce_hand_computed():
    """The paper's CE alternative: binary CE of sigmoid(pred) vs the soft target, by hand; pos_weight too."""
    pred = np.array([[[0.0, 2.0, -1.0]]], np.float32)
    target = np.array([[[1.0, 0.25, 0.0]]], np.float32)
    sig = 1 / (1 + np.exp(-pred.astype(np.float64)))
    err = -(target * np.log(sig) + (1 - target) * np.log(1 - sig))
    assert np.isclose(losses.quality_loss(pred, target, kind="ce"), err.mean(), rtol=1e-6)
    assert np.isclose(losses.quality_loss(pred[..., None], target, kind="ce"), err.mean(), rtol=1e-6)
    w = 1 + 4.0 * target
    assert np.isclose(losses.quality_loss(pred, target, 4.0, "ce"), (w * err).sum() / w.sum(), rtol=1e-6)
    assert np.isclose(losses.quality_loss(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), kind="ce"), np.log(2))
    with pytest.raises(ValueError, match="quality loss kind"):
        losses.quality_loss(pred, target, kind="mse")


def test_fss_fg_weight_is_class_weighted_ce():
    logits = _rand(3, 2, 5, 6, 2)
    aux = [_rand(4, 2, 5, 6, 2)]
    lab = np.random.default_rng(9).choice([0, 1, 255], (2, 5, 6))
    got, m = losses.fss_loss(logits, lab, aux, aux_weight=0.5, fg_weight=3.0)
    main = losses.weighted_cross_entropy(logits, lab, (1.0, 3.0))
    assert np.isclose(m["ce"], main) and np.isclose(got, main + 0.5 * losses.weighted_cross_entropy(aux[0], lab, (1.0, 3.0)))
    plain, _ = losses.fss_loss(logits, lab, aux, aux_weight=0.5)
    assert not np.isclose(got, plain)


def test_scl_support_loss_sums_each_pass_with_its_own_aux_mean():
    rng = np.random.default_rng(0)
    labels = jnp.asarray(rng.integers(0, 2, (2, 5, 5)))
    logits = [jnp.asarray(rng.normal(size=(2, 5, 5, 2)), jnp.float32) for _ in range(6)]
    main, aux = logits[:2], logits[2:]  # pass 1: aux[0:2], pass 2: aux[2:4]
    ce = [losses.weighted_cross_entropy(x, labels) for x in logits]
    want = ce[0] + 0.5 * (ce[2] + ce[3]) / 2 + ce[1] + 0.5 * (ce[4] + ce[5]) / 2
    np.testing.assert_allclose(losses.scl_support_loss(main, aux, labels, aux_weight=0.5), want, rtol=1e-6)


def test_grasp_map_targets_and_losses():
    from fsg_jax.data.bins import angle_bin_centres

    grasp = jnp.array([[[1, 0]]])
    batch = {"grasp": grasp, "angle": jnp.array([[[4, 4]]]), "width": jnp.array([[[20, 3]]])}
    t = losses.grasp_map_targets(batch)
    theta = float(angle_bin_centres(18)[4])
    np.testing.assert_allclose(t["pos"], [[[1, 0]]])
    np.testing.assert_allclose(t["cos"], [[[np.cos(2 * theta), 0]]], atol=1e-6)
    np.testing.assert_allclose(t["sin"], [[[np.sin(2 * theta), 0]]], atol=1e-6)
    np.testing.assert_allclose(t["width"], [[[145 / 150, 0]]], atol=1e-6)  # bin clipped to 14: 145 mm
    pred = {k: v + jnp.array([[[2.0, 0.5]]]) for k, v in t.items()}  # errors 2 and 0.5 on every map
    mse, m = losses.grasp_map_loss(pred, t, "mse")
    np.testing.assert_allclose(mse, 4 * (4 + 0.25) / 2, rtol=1e-6)
    np.testing.assert_allclose(m["pos_loss"], (4 + 0.25) / 2, rtol=1e-6)
    sl1, _ = losses.grasp_map_loss(pred, t, "smooth_l1")
    np.testing.assert_allclose(sl1, 4 * (1.5 + 0.125) / 2, rtol=1e-6)
    with pytest.raises(ValueError, match="'mse' or 'smooth_l1'"):
        losses.grasp_map_loss(pred, t, "l1")


def test_optimizer_clip_norm_bounds_the_update():
    import jax.numpy as jnp
    import ml_collections

    from fsg_jax.train.trainer import make_optimizer

    def sgd(clip):
        return ml_collections.ConfigDict(dict(name="sgd", lr=0.1, momentum=0.0, weight_decay=0.0,
                                              schedule="constant", power=0.9, decoupled=False, head_lr_mult=1.0,
                                              clip_norm=clip))

    params = {"a": jnp.zeros(3), "b": jnp.zeros(4)}
    grads = {"a": jnp.full(3, 30.0), "b": jnp.full(4, 40.0)}  # global norm sqrt(3 * 900 + 4 * 1600) = 95.4
    norm = float(np.sqrt(3 * 900 + 4 * 1600))
    for clip, scale in ((None, 1.0), (5.0, 5.0 / norm), (1000.0, 1.0)):
        tx = make_optimizer(sgd(clip), 10)
        updates, _ = tx.update(grads, tx.init(params), params)
        np.testing.assert_allclose(updates["a"], -0.1 * 30.0 * scale, rtol=1e-5)
        np.testing.assert_allclose(updates["b"], -0.1 * 40.0 * scale, rtol=1e-5)
    # (a clip_norm <= 0 is rejected once, by validate_config: tests/train/test_config.py)


UPSTREAM_WIDTH = (0.1, 2, 2, 2, 2, 2, 2, 1.5, 1, 1, 1, 1, 0.8, 0.8, 0.8, 0.3)  # upstream's WIDTH_HEAD weights, as read


class _StubHeads:
    """A stage Runner whose heads return fixed logits (the stage record's loss without a network)."""

    def __init__(self, width_logits):
        self.width_logits = width_logits

    def heads(self, depth, fss_logits=None):
        return {"width": self.width_logits}


def test_width_bin_weights_upstream_vector_and_hand_computed_loss():
    from fsg_jax.train.stages import get_stage

    named = losses.WIDTH_BIN_WEIGHTS
    assert losses.bin_class_weights("upstream", 16, named) == UPSTREAM_WIDTH
    assert losses.bin_class_weights("upstream", 15, named) == UPSTREAM_WIDTH[:15]  # our 15 mm bins
    assert losses.bin_class_weights("paper", 15, named) is None
    with pytest.raises(ValueError, match="16 weights for 17 bins"):
        losses.bin_class_weights("upstream", 17, named)
    # three grasp pixels of bins 0, 1, 7 and one background pixel; the label's probability is 0.5 / 0.25 / 0.1
    p = np.array([0.5, 0.25, 0.1, 0.3])
    labels = np.array([[[0, 1, 7, 3]]])
    logits = np.full((1, 1, 4, 15), 0.0)
    for i, (b, pi) in enumerate(zip(labels[0, 0], p)):  # the other 14 classes share 1 - p equally
        logits[0, 0, i] = np.log((1 - pi) / 14)
        logits[0, 0, i, b] = np.log(pi)
    grasp = np.array([[[1, 1, 1, 0]]])
    nll = -np.log(p[:3])
    paper = nll.mean()
    upstream = (0.1 * nll[0] + 2 * nll[1] + 1.5 * nll[2]) / (0.1 + 2 + 1.5)
    assert upstream > paper * 1.05  # the weights move it: bin 0 counts 20x less than bin 1
    batch = {"width": labels, "grasp": grasp, "query_depth_mm": np.zeros((1, 1, 4), np.float32)}
    loss = get_stage("width").loss
    # upstream's loss as it ran: the background pixel counts too, as bin 0 (its probability there: 0.7 / 14)
    upstream_bg = (0.1 * nll[0] + 2 * nll[1] + 1.5 * nll[2] - 0.1 * np.log(0.7 / 14)) / (0.1 + 2 + 1.5 + 0.1)
    for choice, background, want in (("paper", False, paper), ("upstream", False, upstream),
                                     ("upstream", True, upstream_bg)):
        lc = {"width_bin_weights": choice, "background_bins": background}
        got, _ = loss(_StubHeads(logits.astype(np.float32)), batch, lc)
        assert np.isclose(float(got), want, rtol=1e-5), (choice, background)
