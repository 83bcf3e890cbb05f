"""Few-shot modules: ASGNet, PFENet, SCL-PFENet and their ResNet trunk.

Sizes are tiny (57 x 57 inputs -> 8 x 8 features, the smallest side where the FEM's 1/8 bin is non-empty;
one block per stage, width 8) and compiled functions are shared through module-scoped fixtures.
PyTorch parity uses `fsg_jax.testing.torch_fewshot` (re-implementations written from the reference notes, with
upstream's state_dict names), random weights AND random BatchNorm statistics, eval mode. The last section
checks the PyTorch ASGNet's training mode and the fss step of benchmarks/train_step.py built on it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax.data.seeds import place_seed_points_batch
from fsg_jax.models import cpu
from fsg_jax.models.asgnet import ASGNet, allocate_prototypes, cluster_shot, seed_count
from fsg_jax.models.fewshot_common import normalize_rgb
from fsg_jax.models.pfenet import PFENet
from fsg_jax.models.resnet import ResNet, pspnet_to_sequential_keys, resnet50_v2, trunk_only
from fsg_jax.models.scl import SCLPFENet, two_class_iou
from fsg_jax.models.torch_import import convert_state_dict

TINY = dict(layers=(1, 1, 1, 1), width=8, stem_width=8)
RD = 16
B, K, H = 2, 3, 57
MODELS = {"asgnet": ASGNet, "pfenet": PFENet, "scl": SCLPFENet}


def rel_l2(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def n_params(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


# ------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def episode():
    """B = 2 episodes of K = 3 shots: big, small (MAP) and wide masks; random, full and empty masks."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(B, H, H, 3)).astype(np.float32)
    s = rng.normal(size=(B, K, H, H, 3)).astype(np.float32)
    sm = np.zeros((B, K, H, H), np.float32)
    sm[0, 0, 5:50, 8:52] = 1
    sm[0, 0, 10:15, 10:15] = 255  # ignore label inside the target
    sm[0, 1, 20:30, 20:30] = 1
    sm[0, 2, 3:40, 10:57] = 1
    sm[1, 0] = rng.random((H, H)) < 0.5
    sm[1, 1] = 1
    # (the 8 x 8 grid only holds 64 cells: avg_sp_area 8 instead of 100 to get 2..5 seeds)
    seeds = place_seed_points_batch(sm, 8, avg_sp_area=8)
    assert {int(n) for n in seed_count(jnp.asarray(seeds)).reshape(-1)} >= {0, 4, 5}
    return {"q": q, "s": s, "sm": sm, "seeds": seeds}


def args_of(name, ep, k=K, dtype=np.float32):
    q, s, sm = ep["q"].astype(dtype), ep["s"][:, :k].astype(dtype), ep["sm"][:, :k]
    return (q, s, sm, ep["seeds"][:, :k]) if name == "asgnet" else (q, s, sm)


def zeros_like_template(model, *args):
    shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), *args)
    return jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), shapes)


@functools.lru_cache(maxsize=None)
def jitted(name, dtype=jnp.float32, combined=False):
    """One compiled function per (model, dtype[, combined]); shapes fix the rest.

    combined=True returns (__call__, decode(encode_support)) from one program, so that the torch parity
    and the cached-support tests share a single compilation.
    """
    model = MODELS[name](**TINY, reduce_dim=RD, dtype=dtype)
    if not combined:
        return model, jax.jit(model.apply)

    def both(v, *args):
        code = model.apply(v, *args[1:], method=MODELS[name].encode_support)
        return model.apply(v, *args), model.apply(v, args[0], code, method=MODELS[name].decode), code

    return model, jax.jit(both)


def random_variables(model, args, seed):
    """Random Flax variables (random BatchNorm statistics too), made in numpy: nothing to compile."""
    rng = np.random.default_rng(seed)
    template = zeros_like_template(model, *args)

    def leaf(path, x):
        name = path[-1].key
        if name == "var":
            return rng.uniform(0.5, 2.0, x.shape).astype(np.float32)
        if name == "scale":
            return rng.uniform(0.5, 1.5, x.shape).astype(np.float32)
        if name in ("mean", "bias"):
            return (0.2 * rng.normal(size=x.shape)).astype(np.float32)
        fan_in = int(np.prod(x.shape[:-1]))
        return rng.uniform(-1, 1, x.shape).astype(np.float32) / np.sqrt(fan_in)  # PyTorch's default scale

    return jax.tree_util.tree_map_with_path(leaf, template)


@pytest.fixture(scope="module")
def flax_variables(episode):
    return {name: random_variables(jitted(name)[0], args_of(name, episode), i) for i, name in enumerate(MODELS)}


@pytest.fixture(scope="module")
def torch_refs():
    torch = pytest.importorskip("torch")
    from fsg_jax.testing import torch_fewshot as R

    torch.manual_seed(0)
    refs = {"asgnet": R.ASGNetRef(TINY["layers"], 8, 8, rd=RD), "pfenet": R.PFENetRef(TINY["layers"], 8, 8, rd=RD),
            "scl": R.SCLRef(TINY["layers"], 8, 8, rd=RD)}
    for ref in refs.values():
        for path, mod in ref.named_modules():
            if isinstance(mod, torch.nn.Conv2d) and path.startswith("layer"):
                # upstream ResNet's own init; PyTorch's default (3x smaller) leaves the toy trunk's layer4
                # features nearly parallel, and the prior's min-max normalisation then amplifies float32
                # rounding to ~1e-4 in torch itself (measured: torch f32 vs f64 up to 2e-4)
                torch.nn.init.kaiming_normal_(mod.weight, mode="fan_out", nonlinearity="relu")
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.normal_(0, 0.2)
                mod.running_var.uniform_(0.5, 2.0)
                mod.weight.data.uniform_(0.5, 1.5)
                mod.bias.data.normal_(0, 0.2)
        ref.eval()
    return refs


def torch_forward(ref, name, ep, k, double=False):
    import torch

    cast = (lambda t: t.double()) if double else (lambda t: t)
    q = cast(torch.from_numpy(ep["q"]).permute(0, 3, 1, 2))
    s = cast(torch.from_numpy(ep["s"][:, :k]).permute(0, 1, 4, 2, 3))
    sm = cast(torch.from_numpy(ep["sm"][:, :k]))
    args = (q, s, sm, torch.from_numpy(ep["seeds"][:, :k]).long()) if name == "asgnet" else (q, s, sm)
    with torch.no_grad():
        model = ref.double() if double else ref.float()
        out = model(*args).permute(0, 2, 3, 1).numpy()
    ref.float()
    return out


# --------------------------------------------------------------------------------- parameter counts
def test_parameter_counts_match_upstream():
    sds = jax.ShapeDtypeStruct
    counts = {}
    for name, cls, k in [("asgnet", ASGNet, 5), ("pfenet", PFENet, 5), ("scl", SCLPFENet, 1)]:
        # full-size modules, shapes only (no compute); the counts do not depend on the input size
        args = [sds((1, H, H, 3), jnp.float32), sds((1, k, H, H, 3), jnp.float32), sds((1, k, H, H), jnp.float32)]
        args += [sds((1, k, 5, 2), jnp.int32)] if name == "asgnet" else []
        p = jax.eval_shape(cls().init, jax.random.PRNGKey(0), *args)["params"]
        trunk = {key: v for key, v in p.items() if key.startswith("layer")}
        counts[name] = (n_params(p) - n_params(trunk), n_params(trunk))
        if name == "asgnet":
            counts["asgnet_l0_3"] = n_params({k_: v for k_, v in trunk.items() if not k_.startswith("layer4")})
    # "heads" = every learnable parameter outside the (frozen) ResNet layer0..4 (reference notes §7)
    assert counts["asgnet"] == (10_423_818, 23_631_808)
    assert counts["pfenet"] == (10_817_034, 23_631_808)
    assert counts["scl"] == (11_865_610, 23_631_808)
    assert counts["asgnet_l0_3"] == 8_667_072
    r = jax.eval_shape(resnet50_v2().init, jax.random.PRNGKey(0), jax.ShapeDtypeStruct((1, H, H, 3), jnp.float32))
    assert n_params(r["params"]) == 23_631_808
    assert {"conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "layer1", "layer2", "layer3", "layer4"} == set(r["params"])
    assert set(r["params"]["layer1"]["0"]) == {"conv1", "bn1", "conv2", "bn2", "conv3", "bn3", "downsample.0",
                                              "downsample.1"}


# ------------------------------------------------------------------------------- clustering and GPA
def loop_prototypes(feat, mask, seeds, n_iter):
    """Straightforward upstream-style SGC / MAP of one shot (ROI gather, Python branches), numpy float64."""
    feat, mask = np.asarray(feat, np.float64), np.asarray(mask, np.float64)
    num_sp = max(np.count_nonzero(seeds[:, 0]), np.count_nonzero(seeds[:, 1]))
    if num_sp <= 1:
        return [(feat * mask[..., None]).sum((0, 1)) / (mask.sum() + 0.0005)]
    h, w, _ = feat.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    full = np.concatenate([feat, rows[..., None], cols[..., None]], -1)
    roi = full[mask == 1]  # (N, C + 2)
    centres = [np.concatenate([feat[r, c], [r, c]]) for r, c in seeds[:num_sp]]
    for _ in range(n_iter):
        new = []
        for cen in centres:
            d = (roi - cen) ** 2
            q = np.exp(-np.sqrt(d[:, :-2].sum(1) + d[:, -2:].sum(1) / 100))
            new.append((roi * (q / q.sum())[:, None]).sum(0) if len(roi) else np.zeros_like(cen))
        centres = new
    return [c[:-2] for c in centres]


def test_static_clustering_equals_loop():
    rng = np.random.default_rng(1)
    h = w = 9
    cases = []
    for n in range(8):
        mask = (rng.random((h, w)) < 0.6).astype(np.float32)
        seeds = np.zeros((5, 2), np.int32)
        n_seeds = [0, 1, 5, 3, 2, 4, 5, 5][n]
        for i in range(n_seeds):
            seeds[i] = rng.integers(1, h, 2)
        if n == 6:
            seeds[1] = (0, 3)  # (0, 3) and (3, 0) -> counted as 4 of 5 (upstream's rule), last seed dropped
            seeds[2] = (3, 0)
        if n == 7:
            mask[:] = 0  # seeds but an empty ROI -> zero prototypes, like upstream's empty sums
        cases.append((rng.normal(size=(h, w, 6)).astype(np.float32) * 2, mask, seeds))
    feats, masks, seeds = (np.stack(x) for x in zip(*cases))
    for n_iter in (5, 10):
        protos, valid = jax.jit(jax.vmap(lambda f, m, s: cluster_shot(f, m, s, n_iter)))(feats, masks, seeds)
        for i, (f, m, s) in enumerate(cases):
            want = loop_prototypes(f, m, s, n_iter)
            assert np.asarray(valid[i]).sum() == len(want) and np.asarray(valid[i])[:len(want)].all()
            np.testing.assert_allclose(np.asarray(protos[i])[:len(want)], np.stack(want), rtol=2e-5, atol=2e-5)
            assert not np.asarray(protos[i])[len(want):].any()
    assert [int(n) for n in seed_count(jnp.asarray(seeds))] == [0, 1, 5, 3, 2, 4, 4, 5]


def test_guided_prototype_allocation_equals_loop():
    rng = np.random.default_rng(2)
    fq = rng.normal(size=(2, 5, 4, 6)).astype(np.float32)
    protos = rng.normal(size=(2, 7, 6)).astype(np.float32)
    valid = rng.random((2, 7)) < 0.5
    valid[:, 0] = True
    protos[~valid] = 0
    guide, prob = jax.jit(allocate_prototypes)(fq, protos, valid)
    for b in range(2):
        p = protos[b][valid[b]]
        for y in range(5):
            for x in range(4):
                f = fq[b, y, x]
                cos = p @ f / (np.maximum(np.linalg.norm(p, axis=1), 1e-7) * max(np.linalg.norm(f), 1e-7))
                np.testing.assert_allclose(prob[b, y, x, 0], cos.sum(), rtol=1e-5, atol=1e-6)
                np.testing.assert_array_equal(np.asarray(guide[b, y, x]), np.concatenate([f, p[np.argmax(cos)]]))


def test_two_class_iou():
    pred = jnp.array([[[0, 1], [1, 1]], [[1, 1], [1, 1]]])
    label = jnp.array([[[0, 1], [0, 255]], [[1, 1], [1, 1]]])
    # episode 0: bg IoU 1/2, fg IoU 1/2 (pixel (1,1) ignored); episode 1: only fg present -> 1
    np.testing.assert_allclose(np.asarray(two_class_iou(pred, label)), [0.5, 1.0])


# ------------------------------------------------------------------------------------- torch parity
PARITY_CASES = [("asgnet", K), ("pfenet", K), ("scl", 1), ("scl", K)]


@pytest.mark.parametrize("name,k", PARITY_CASES)
def test_torch_parity_float32(name, k, episode, torch_refs):
    ref = torch_refs[name]
    want32 = torch_forward(ref, name, episode, k)
    want64 = torch_forward(ref, name, episode, k, double=True)
    model, fn = jitted(name, combined=True)
    args = args_of(name, episode, k)
    variables = convert_state_dict(zeros_like_template(model, *args), ref.state_dict())
    got = np.asarray(fn(variables, *args)[0])
    assert got.shape == (B, H, H, 2) and got.dtype == np.float32
    err, torch_own = rel_l2(got, want32), rel_l2(want32, want64)
    print(f"{name} K={k}: rel L2 vs torch f32 {err:.2e}, torch f32 vs f64 {torch_own:.2e}, "
          f"ours vs torch f64 {rel_l2(got, want64):.2e}")
    assert err < 1e-4 and rel_l2(got, want64) < 1e-4


@pytest.mark.parametrize("name,k", [("asgnet", K), ("scl", K)])  # SCL covers PFENet's prior and FEM
def test_torch_parity_float64_pins_semantics(name, k, episode, torch_refs):
    """Both sides in float64: equal to ~1e-9 (float32 interpolation matrices), i.e. the same function."""
    ref = torch_refs[name]
    want = torch_forward(ref, name, episode, k, double=True)
    with jax.enable_x64(True):
        model, fn = jitted(name, jnp.float64)
        args = args_of(name, episode, k, np.float64)
        variables = convert_state_dict(zeros_like_template(model, *args), ref.state_dict())
        got = np.asarray(fn(variables, *args))
    assert got.dtype == np.float64
    # ASGNet: near-tied prototypes (soft k-means centres that converge together) can swap in the argmax
    # at ~1e-7; the others are limited by the float32 interpolation matrices of layers.py.
    assert rel_l2(got, want) < (1e-6 if name == "asgnet" else 1e-7)


def test_resnet_trunk_parity_and_pspnet_names(torch_refs, episode):
    torch = pytest.importorskip("torch")
    ref = torch_refs["pfenet"]
    sd = {k: v for k, v in ref.state_dict().items() if k.startswith("layer")}
    # resnet50_v2.pth layout: stem at the top level (conv1, bn1, ...), plus an fc head
    seq_to_psp = {"layer0.0": "conv1", "layer0.1": "bn1", "layer0.3": "conv2", "layer0.4": "bn2",
                  "layer0.6": "conv3", "layer0.7": "bn3"}
    psp = {}
    for key, v in sd.items():
        head = key.rsplit(".", 1)[0]
        psp[key.replace(head, seq_to_psp[head], 1) if head in seq_to_psp else key] = v
    psp["fc.weight"], psp["fc.bias"] = torch.zeros(10, 256), torch.zeros(10)
    assert pspnet_to_sequential_keys(psp).keys() == sd.keys()
    # initialising a few-shot model's trunk from a resnet50_v2.pth-style file
    template = zeros_like_template(ASGNet(**TINY, reduce_dim=RD), *args_of("asgnet", episode))
    trunk = convert_state_dict(trunk_only(template), pspnet_to_sequential_keys(psp))
    np.testing.assert_array_equal(trunk["params"]["layer0.0"]["kernel"],
                                  psp["conv1.weight"].numpy().transpose(2, 3, 1, 0))
    assert set(trunk["params"]) == {"layer0.0", "layer0.1", "layer0.3", "layer0.4", "layer0.6", "layer0.7",
                                    "layer1", "layer2", "layer3", "layer4"}
    model = ResNet(**TINY, stem_layout="pspnet")
    x = episode["q"]
    variables = convert_state_dict(zeros_like_template(model, x), {k: v for k, v in psp.items() if "fc" not in k})
    got = jax.jit(model.apply)(variables, x)
    with torch.no_grad():
        xt = torch.from_numpy(x).permute(0, 3, 1, 2)
        f0 = ref.layer0(xt)
        f1 = ref.layer1(f0)
        f2 = ref.layer2(f1)
        f4 = ref.layer4(ref.layer3(f2))
    assert got["layer0"].shape == (B, 15, 15, 16) and got["layer4"].shape == (B, 8, 8, 256)
    assert rel_l2(got["layer2"], f2.permute(0, 2, 3, 1).numpy()) < 1e-5
    assert rel_l2(got["layer4"], f4.permute(0, 2, 3, 1).numpy()) < 1e-5


# ------------------------------------------------------------------- cached support, jit, dtypes, train
@pytest.mark.parametrize("name,k", PARITY_CASES)
def test_encode_support_then_decode_equals_call(name, k, episode, flax_variables):
    v = flax_variables[name]
    args = args_of(name, episode, k)
    full, cached, code = jitted(name, combined=True)[1](v, *args)
    full, cached = np.asarray(full), np.asarray(cached)
    np.testing.assert_allclose(cached, full, rtol=1e-6, atol=1e-6)
    assert np.isfinite(full).all() and full.std() > 0
    assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(code))  # a plain pytree
    if name == "asgnet":
        assert code["prototypes"].shape == (B, k * 5, RD) and code["valid"].shape == (B, k * 5)
        # shots with 0 / 1 seed use one MAP prototype, the others as many as seeds
        counts = np.asarray(seed_count(jnp.asarray(episode["seeds"][:, :k])))
        want = np.where(counts >= 2, counts, 1)
        np.testing.assert_array_equal(np.asarray(code["valid"]).reshape(B, k, 5).sum(-1), want)
    if name == "scl" and k > 1:
        w = np.asarray(code["weights"])
        assert w.shape == (B, k) and ((w >= 0) & (w <= 1)).all() and w.std() > 0
    if name == "scl" and k == 1:
        np.testing.assert_array_equal(np.asarray(code["weights"]), np.ones((B, 1)))


def test_bfloat16_close_to_float32(episode, flax_variables):
    v = flax_variables["asgnet"]
    args = args_of("asgnet", episode)
    f32 = np.asarray(jitted("asgnet", combined=True)[1](v, *args)[0])
    bf16 = jitted("asgnet", jnp.bfloat16)[1](v, *args)
    assert bf16.dtype == jnp.float32  # logits are returned in float32 whatever the compute dtype
    bf16 = np.asarray(bf16)
    print(f"bf16 vs f32: rel L2 {rel_l2(bf16, f32):.2e}, argmax agreement {(bf16.argmax(-1) == f32.argmax(-1)).mean():.4f}")
    assert 1e-5 < rel_l2(bf16, f32) < 0.02  # measured 1.7e-3; > 0 shows bfloat16 compute is in effect
    assert (bf16.argmax(-1) == f32.argmax(-1)).mean() > 0.95


def test_train_mode_aux_outputs_and_batch_stats(episode, flax_variables):
    v = flax_variables["asgnet"]
    args = args_of("asgnet", episode)
    model = ASGNet(**TINY, reduce_dim=RD)

    @jax.jit
    def train_apply(v, key):
        return model.apply(v, *args, train=True, return_aux=True, rngs={"dropout": key}, mutable=["batch_stats"])

    (logits, aux), new_state = train_apply(v, jax.random.PRNGKey(0))
    (logits2, _), _ = train_apply(v, jax.random.PRNGKey(1))
    assert len(aux["query_aux"]) == 4 and all(a.shape == (B, H, H, 2) for a in aux["query_aux"])
    assert np.isfinite(np.asarray(logits)).all() and not np.allclose(logits, logits2)  # dropout active
    old = np.asarray(v["batch_stats"]["layer1"]["0"]["bn1"]["mean"])
    new = np.asarray(new_state["batch_stats"]["layer1"]["0"]["bn1"]["mean"])
    assert not np.allclose(old, new)  # BatchNorm with batch statistics, running averages updated


def test_scl_train_outputs_structure(episode, flax_variables):
    # Traced only (compiling SCL's three FEM passes in train mode costs ~20 s); values of the shared
    # pieces are covered by the parity tests and by ASGNet's train-mode test.
    v = flax_variables["scl"]
    model = SCLPFENet(**TINY, reduce_dim=RD)
    train = lambda k: (lambda v: model.apply(v, *args_of("scl", episode, k), train=True, return_aux=True,
                                             rngs={"dropout": jax.random.PRNGKey(0)}, mutable=["batch_stats"]))
    (logits, aux), _ = jax.eval_shape(train(1), v)
    assert logits.shape == (B, H, H, 2)
    assert len(aux["query_aux"]) == 4 and len(aux["support_main"]) == 2 and len(aux["support_aux"]) == 8
    assert {a.shape for a in aux["support_main"] + aux["support_aux"]} == {(B, H, H, 2)}
    with pytest.raises(ValueError, match="1-shot only"):
        jax.eval_shape(train(K), v)


def test_argument_errors_name_the_argument(episode, flax_variables):
    v = flax_variables["asgnet"]
    q, s, sm, seeds = args_of("asgnet", episode)
    model = ASGNet(**TINY, reduce_dim=RD)
    check = lambda *a: jax.eval_shape(lambda v: model.apply(v, *a), v)
    with pytest.raises(ValueError, match="seeds must be"):
        check(q, s, sm, seeds[:, :, :3])
    with pytest.raises(ValueError, match="support_masks must be"):
        check(q, s, sm[:, :2], seeds)
    with pytest.raises(ValueError, match=r"query height and width must satisfy \(size - 1\) % 8 == 0"):
        check(q[:, :56, :56], s, sm, seeds)
    with pytest.raises(ValueError, match="empty bin"):
        small = ASGNet(**TINY, reduce_dim=RD)
        jax.eval_shape(small.init, jax.random.PRNGKey(0), q[:, :41, :41], s[:, :, :41, :41], sm[:, :, :41, :41],
                       seeds)


def test_normalize_rgb():
    x = np.array([[0.485, 0.456, 0.406], [0.714, 0.68, 0.631]], np.float32) * 255
    np.testing.assert_allclose(np.asarray(normalize_rgb(x)), [[0, 0, 0], [1, 1, 1]], atol=1e-5)


def test_prior_passes_no_gradient():
    # upstream computes the prior under no_grad; with the quick configs' trainable trunk, d|s|/ds at the
    # masked-out (all-zero) support features would otherwise make every gradient NaN
    from fsg_jax.models.pfenet import shot_priors

    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(1, 4, 4, 8)), jnp.float32)
    s = jnp.asarray(rng.normal(size=(1, 2, 4, 4, 8)), jnp.float32).at[:, :, :2].set(0.0)
    gq, gs = jax.grad(lambda q, s: jnp.sum(shot_priors(q, s) ** 2), argnums=(0, 1))(q, s)
    assert np.isfinite(np.asarray(shot_priors(q, s))).all()
    assert not np.any(np.asarray(gq)) and not np.any(np.asarray(gs))
def _trunk_outputs(intermediates) -> list:
    """Every captured ResNet `__call__` output (a feature dict per call) of a `capture_intermediates` tree."""
    found = []

    def walk(node):
        for k, sub in node.items():
            if k == "__call__" and isinstance(sub, tuple):
                found.extend(x for x in sub if isinstance(x, dict) and "layer0" in x)
            elif isinstance(sub, dict):
                walk(sub)

    walk(intermediates)
    return found


def test_asgnet_frozen_trunk_runs_on_running_averages(episode, flax_variables):
    # The fss stage's frozen trunk: inside a train-mode call (dropout on, SGC train iterations) the trunk
    # must produce the eval-mode features and leave its batch_stats as they were; unfrozen, it trains
    # with batch statistics as before.
    v = flax_variables["asgnet"]
    args = args_of("asgnet", episode)
    q, s = args[0], args[1]
    is_trunk = lambda mdl, method: isinstance(mdl, ResNet) and method == "__call__"  # noqa: E731

    @jax.jit
    def run(v, key):
        out = {}
        for frozen in (True, False):
            model = ASGNet(**TINY, reduce_dim=RD, frozen_trunk=frozen)
            out[frozen] = model.apply(v, *args, train=True, rngs={"dropout": key}, capture_intermediates=is_trunk,
                                      mutable=["batch_stats", "intermediates"])
        ref = ASGNet(**TINY, reduce_dim=RD)
        eval_q = ref.apply(v, q, False, method=lambda m, x, t: m.trunk(x, t, last_layer=3))
        eval_s = ref.apply(v, s.reshape((-1,) + s.shape[2:]), False, method=lambda m, x, t: m.trunk(x, t, last_layer=3))
        return out, eval_q, eval_s

    out, eval_q, eval_s = run(v, jax.random.PRNGKey(0))
    out2, _, _ = run(v, jax.random.PRNGKey(1))
    (logits, state), (_, state_free) = out[True], out[False]
    feats = _trunk_outputs(state["intermediates"])
    assert len(feats) == 2  # train mode: supports and query through the trunk separately
    support_feats, query_feats = feats
    for name in ("layer0", "layer1", "layer2", "layer3"):
        np.testing.assert_allclose(query_feats[name], eval_q[name], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(support_feats[name], eval_s[name], rtol=1e-6, atol=1e-6)
    assert_trees_equal_np(state["batch_stats"], v["batch_stats"])  # running averages untouched
    assert not np.allclose(logits, out2[True][0])  # the head still drops out
    # trunk trainable: batch statistics, running averages updated (the behaviour before frozen_trunk)
    free_query = _trunk_outputs(state_free["intermediates"])[1]
    assert not np.allclose(free_query["layer3"], eval_q["layer3"], atol=1e-3)
    old = np.asarray(v["batch_stats"]["layer1"]["0"]["bn1"]["mean"])
    assert not np.allclose(old, np.asarray(state_free["batch_stats"]["layer1"]["0"]["bn1"]["mean"]))


def test_pfenet_scl_frozen_trunk_runs_on_running_averages(episode, flax_variables):
    # PFENet's query layer4 (for the prior) and masked support layer4 come from the trunk only; SCL
    # inherits both methods and the field.
    v = flax_variables["pfenet"]
    q, s, sm = args_of("pfenet", episode)

    @jax.jit
    def run(v, key):
        out = {}
        for frozen, train in ((True, True), (False, False), (False, True)):
            model = PFENet(**TINY, reduce_dim=RD, frozen_trunk=frozen)
            kw = dict(rngs={"dropout": key}, mutable=["batch_stats"]) if train else {}
            out[frozen, train] = (model.apply(v, q, train, method=PFENet._query_features, **kw),
                                  model.apply(v, s, sm, train, method=PFENet._support_features, **kw))
        return out

    out = run(v, jax.random.PRNGKey(0))
    ((_, q4_frozen), q_state), ((_, l4_frozen, _), s_state) = out[True, True]
    (_, q4_eval), (_, l4_eval, _) = out[False, False]
    ((_, q4_free), _), _ = out[False, True]
    np.testing.assert_allclose(q4_frozen, q4_eval, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(l4_frozen, l4_eval, rtol=1e-6, atol=1e-6)
    assert_trees_equal_np(q_state["batch_stats"], v["batch_stats"])
    assert_trees_equal_np(s_state["batch_stats"], v["batch_stats"])
    assert not np.allclose(q4_free, q4_eval, atol=1e-3)
    assert SCLPFENet(**TINY, frozen_trunk=True).frozen_trunk


def assert_trees_equal_np(a, b):
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (p, x), (_, y) in zip(la, lb):
        assert np.array_equal(np.asarray(x), np.asarray(y)), p


def test_asgnet_per_image_trunk_passes_equal_the_batched_pass(episode, flax_variables, monkeypatch):
    """With the CPU's `map_images`, large eval images run the trunk one image at a time (a scan): the same
    logits and support code."""
    model = ASGNet(**TINY, reduce_dim=RD, map_images=cpu.map_images)
    v, args = flax_variables["asgnet"], args_of("asgnet", episode)

    def run():
        out = model.apply(v, *args)
        code = model.apply(v, *args[1:], method=ASGNet.encode_support)
        return np.asarray(out), jax.tree_util.tree_map(np.asarray, code)

    monkeypatch.setattr(cpu, "PER_IMAGE_MIN_PIXELS", 10**9)
    batched, code_b = run()
    monkeypatch.setattr(cpu, "PER_IMAGE_MIN_PIXELS", 1)
    assert "scan" in str(jax.make_jaxpr(lambda *a: model.apply(v, *a))(*args))
    per_image, code_p = run()
    np.testing.assert_allclose(per_image, batched, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(code_p["prototypes"], code_b["prototypes"], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(code_p["valid"], code_b["valid"])


# ------------------------------------------------- the PyTorch ASGNet in training mode (fss benchmark side)
def frozen_trunk_ref(torch_refs, **kwargs):
    """`ASGNetRef(frozen_trunk=True)` with the parity tests' weights, loaded strictly: the state_dict names
    are those of the eval-mode reference."""
    from fsg_jax.testing import torch_fewshot as R

    ref = R.ASGNetRef(TINY["layers"], 8, 8, rd=RD, frozen_trunk=True, **kwargs)
    ref.load_state_dict(torch_refs["asgnet"].state_dict())
    return ref


def dropout_off(ref):
    """Only the Dropout2d modules in eval mode (the rest keeps its mode)."""
    import torch

    for mod in ref.modules():
        if isinstance(mod, torch.nn.Dropout2d):
            mod.eval()
    return ref


def torch_args(ep, k=K):
    import torch

    return (torch.from_numpy(ep["q"]).permute(0, 3, 1, 2), torch.from_numpy(ep["s"][:, :k]).permute(0, 1, 4, 2, 3),
            torch.from_numpy(ep["sm"][:, :k]), torch.from_numpy(ep["seeds"][:, :k]).long())


def test_asgnet_ref_train_mode_without_dropout_equals_eval(episode, torch_refs):
    """Training mode with the dropout modules off and train_iter = eval_iter computes the eval logits exactly
    (the frozen trunk stays on its running averages); with dropout on it does not."""
    torch = pytest.importorskip("torch")
    args = torch_args(episode)
    with torch.no_grad():
        want = torch_refs["asgnet"](*args)
    ref = frozen_trunk_ref(torch_refs, train_iter=5)
    with torch.no_grad():
        assert torch.equal(ref.eval()(*args), want)
    ref.train()
    assert ref.training and not any(getattr(ref, name).training for name in ("layer0", "layer1", "layer4"))
    got = dropout_off(ref)(*args)
    assert got.requires_grad and torch.equal(got.detach(), want)
    assert not torch.allclose(ref.train()(*args), want, atol=1e-3)  # Dropout2d active again


def test_asgnet_ref_train_mode_clusters_with_train_iter(episode, torch_refs):
    """`.train()` clusters with train_iter = 10 iterations: `cluster(..., n_iter=10)` on the same features, and
    the JAX `cluster_shot(..., 10)`; `.eval()` with 5, which differs on the shots with >= 2 superpixels."""
    torch = pytest.importorskip("torch")
    from fsg_jax.testing import torch_fewshot as R

    ref = dropout_off(frozen_trunk_ref(torch_refs).train())
    assert ref.train_iter == 10 and ref.eval_iter == 5
    _, s, sm, seeds = torch_args(episode)
    got = ref.encode_support(s, sm, seeds)
    with torch.no_grad():
        shots = [(ref.feats(s[:, k]), R.interp((sm[:, k] == 1).float()[:, None], (8, 8))) for k in range(K)]
        jax_cluster = jax.jit(jax.vmap(lambda f, m, sd: cluster_shot(f, m, sd, 10)))
        for b in range(B):
            per_shot = [R.cluster(fs[b], m[b, 0], seeds[b, k], 10) for k, (fs, m) in enumerate(shots)]
            assert torch.equal(got[b], torch.stack([p for shot in per_shot for p in shot], 1))
            protos, valid = jax_cluster(np.stack([fs[b].permute(1, 2, 0).numpy() for fs, _ in shots]),
                                        np.stack([m[b, 0].numpy() for _, m in shots]), seeds[b].numpy())
            for k, shot in enumerate(per_shot):
                np.testing.assert_allclose(np.asarray(protos[k])[np.asarray(valid[k])], torch.stack(shot).numpy(),
                                           rtol=1e-4, atol=1e-4)
        five = ref.eval().encode_support(s, sm, seeds)
        assert (np.asarray(seed_count(jnp.asarray(episode["seeds"]))) >= 2).any(axis=1).all()  # SGC in each episode
        for b in range(B):
            want = [p for k, (fs, m) in enumerate(shots) for p in R.cluster(fs[b], m[b, 0], seeds[b, k], 5)]
            assert torch.equal(five[b], torch.stack(want, 1))
            assert (got[b] - five[b]).abs().max() > 1e-6  # soft k-means has nearly converged by 5, not quite


def test_asgnet_ref_aux_logits_are_the_inner_classifiers_per_bin(episode, torch_refs):
    """One auxiliary logit map per pyramid bin: `inner_cls[idx]` applied to that bin's b x b FEM feature (the
    one that, upsampled, feeds res1 and the main logits), upsampled to the input size."""
    torch = pytest.importorskip("torch")
    from fsg_jax.models.fewshot_common import pyramid_bins
    from fsg_jax.testing import torch_fewshot as R

    ref = dropout_off(frozen_trunk_ref(torch_refs).train())
    seen = {}
    hooks = [ref.inner_cls[i].register_forward_pre_hook(lambda mod, inp, i=i: seen.__setitem__(i, inp[0]))
             for i in range(len(ref.inner_cls))]
    hooks.append(ref.res1.register_forward_pre_hook(lambda mod, inp: seen.__setitem__("res1", inp[0])))
    logits, aux = ref(*torch_args(episode), return_aux=True)
    for h in hooks:
        h.remove()
    assert logits.shape == (B, 2, H, H) and len(aux) == len(ref.scales) == 4
    pyramid = seen["res1"].split(RD, 1)
    with torch.no_grad():
        for i, side in enumerate(pyramid_bins(8, ref.scales)):
            assert seen[i].shape == (B, RD, side, side)
            assert torch.equal(aux[i], R.interp(ref.inner_cls[i](seen[i]), (H, H)))
            assert torch.equal(pyramid[i], R.interp(seen[i], (8, 8)))


def test_asgnet_ref_aux_logits_equal_jax(episode, torch_refs):
    """Eval-mode aux logits of the PyTorch reference = the JAX ASGNet's `query_aux` on converted weights."""
    torch = pytest.importorskip("torch")
    ref = torch_refs["asgnet"]
    with torch.no_grad():
        logits_t, aux_t = ref(*torch_args(episode), return_aux=True)
    model = ASGNet(**TINY, reduce_dim=RD)
    args = args_of("asgnet", episode)
    variables = convert_state_dict(zeros_like_template(model, *args), ref.state_dict())
    logits, aux = jax.jit(lambda v, *a: model.apply(v, *a, return_aux=True))(variables, *args)
    assert rel_l2(logits, logits_t.permute(0, 2, 3, 1).numpy()) < 1e-4
    assert len(aux["query_aux"]) == len(aux_t) == 4
    for a, t in zip(aux["query_aux"], aux_t):
        assert rel_l2(a, t.permute(0, 2, 3, 1).numpy()) < 1e-4


def load_train_step_benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "train_step.py"
    spec = importlib.util.spec_from_file_location("train_step_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_torch_fss_benchmark_step_trains_only_the_head():
    """benchmarks/train_step.py's PyTorch fss step: its loss is `losses.fss_loss` (main CE + aux_weight x mean
    aux CE, ignore 255, the quick config's foreground weight) of the forward on `normalize_rgb` inputs; the
    step moves every head parameter and leaves the trunk's weights and BatchNorm statistics bit-identical."""
    torch = pytest.importorskip("torch")
    from fsg_jax.testing import torch_fewshot as R
    from fsg_jax.train import losses
    from fsg_jax.train.config import experiment_path, load_config

    bench = load_train_step_benchmark()
    config = load_config(experiment_path("fss_asgnet.py:quick"))
    config.data.image_size, config.data.shots, config.train.batch_size = H, 2, B
    config.model.fss = dict(TINY, reduce_dim=RD, feat_dropout_rate=0.1, build_layer4=False)
    batch = bench.random_batch(H, B, 2, config.data.max_sp, np.random.default_rng(0))
    batch["fss_label"][:, :5] = losses.IGNORE_LABEL
    torch.manual_seed(0)
    fss = bench.torch_asgnet(config.model, frozen_trunk=True)
    for mod in fss.modules():  # running statistics that a train-mode BatchNorm would visibly move
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.normal_(0, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
    before = {k: v.clone() for k, v in fss.state_dict().items()}
    step = bench.torch_fss_step(fss, config, batch)

    nchw = lambda x, axis: torch.from_numpy(np.moveaxis(np.array(normalize_rgb(x)), -1, axis))  # noqa: E731
    torch.manual_seed(1)
    with torch.no_grad():
        logits, aux = fss(nchw(batch["query_rgb"], 1), nchw(batch["supports"], 2),
                          torch.from_numpy(batch["support_masks"]), torch.from_numpy(batch["seeds"]).long(),
                          return_aux=True)
    nhwc = lambda t: jnp.asarray(t.permute(0, 2, 3, 1).numpy())  # noqa: E731
    want, _ = losses.fss_loss(nhwc(logits), jnp.asarray(batch["fss_label"]), [nhwc(a) for a in aux],
                              config.loss.aux_weight, config.loss.fss_fg_weight)
    torch.manual_seed(1)  # the same dropout masks
    got = step()
    np.testing.assert_allclose(got, float(want), rtol=1e-5)

    after = fss.state_dict()
    assert after.keys() == before.keys()
    for key, value in before.items():
        if key.split(".")[0] in R.TRUNK:
            assert torch.equal(after[key], value), key  # weights, affine and running statistics
        else:
            assert not torch.equal(after[key], value), key  # every head parameter moved
    assert all(p.grad is None for name, p in fss.named_parameters() if name.split(".")[0] in R.TRUNK)
