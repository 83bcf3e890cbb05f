"""`fsg_jax.hoisting.hoisted_jit`: the same outputs as `jax.jit`, with the variables-only work run once."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsg_jax import hoisting


def _bn_relu(variables, x):
    """Eval BatchNorm + ReLU, written as models/batchnorm.py does, and a kernel transform (36, 9) x w."""
    v = variables
    mul = jax.lax.rsqrt(v["var"] + 1e-5) * v["scale"]
    y = jax.nn.relu((x - v["mean"]) * mul + v["bias"])
    kernel = jnp.dot(v["g"], v["w"].reshape(9, -1))  # grows 4x: still hoisted
    return {"y": y, "z": y @ kernel.reshape(36, -1)[:, : y.shape[-1]].T}


def _variables(seed=0, c=8):
    r = np.random.default_rng(seed)
    return {"var": jnp.asarray(r.uniform(0.5, 2, c), jnp.float32), "scale": jnp.asarray(r.normal(size=c), jnp.float32),
            "mean": jnp.asarray(r.normal(size=c), jnp.float32), "bias": jnp.asarray(r.normal(size=c), jnp.float32),
            "g": jnp.asarray(r.normal(size=(36, 9)), jnp.float32),
            "w": jnp.asarray(r.normal(size=(3, 3, c, 4)), jnp.float32)}


def test_outputs_equal_jit_and_the_variables_only_work_leaves_the_per_call_program():
    v = _variables()
    x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 5, 8)), jnp.float32)
    f = hoisting.hoisted_jit(_bn_relu)
    got, want = f(v, x), jax.jit(_bn_relu)(v, x)
    for k in want:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6, atol=1e-6)
    (program,) = f.programs.values()
    hoisted = collections.Counter(e.primitive.name for e, h in zip(program.jaxpr.eqns, program.hoisted) if h)
    assert hoisted["rsqrt"] == 1 and hoisted["dot_general"] == 1 and hoisted["mul"] == 1
    per_call = {e.primitive.name for e, h in zip(program.jaxpr.eqns, program.hoisted) if not h}
    assert "rsqrt" not in per_call
    # the per-call program (what runs each call) has no rsqrt: the scale is an input
    text = f.compiled(v, x).as_text()
    assert " rsqrt(" not in text and " dot(" in text  # HLO instructions


def test_small_vectors_travel_packed_and_unpacked_variables_are_the_callers_arrays():
    v = _variables()
    x = jnp.asarray(np.random.default_rng(1).normal(size=(2, 5, 8)), jnp.float32)
    want = jax.jit(_bn_relu)(v, x)
    packed, unpacked = hoisting.hoisted_jit(_bn_relu), hoisting.hoisted_jit(_bn_relu, pack_max=0)
    for f in (packed, unpacked):
        got = f(v, x)
        for k in want:
            np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-6, atol=1e-6)
    # packed: mean, bias and the BatchNorm multiplier (8 elements each) are one float32 input; the matmul's
    # (8, 36) operand (sliced and transposed from the kernel transform) is separate, so the per-call
    # program has operand + pack + x = 3 parameters
    (program,) = packed.programs.values()
    separate, packs = program._cached[1]
    assert [p.shape for p in packs] == [(24,)] and len(separate) == 1 and separate[0].shape == (8, 36)
    assert len(jax.tree.leaves(packed.compiled(v, x).args_info)) == 3
    # unpacked: residuals that are variables unchanged (mean, bias) are the caller's arrays, not copies
    (program,) = unpacked.programs.values()
    separate, packs = program._cached[1]
    assert packs == [] and len(separate) == 4
    assert any(r is v["mean"] for r in separate) and any(r is v["bias"] for r in separate)


def test_bound_variables_equal_the_unbound_calls_and_keep_their_own_residuals():
    v0, v1 = _variables(0), _variables(1)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 5, 8)), jnp.float32)
    h = hoisting.hoisted_jit(_bn_relu)
    bound = h.bind(v0)
    want0, want1 = jax.jit(_bn_relu)(v0, x), jax.jit(_bn_relu)(v1, x)
    np.testing.assert_allclose(np.asarray(bound(x)["z"]), np.asarray(want0["z"]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(h(v1, x)["z"]), np.asarray(want1["z"]), rtol=1e-6, atol=1e-6)  # other residuals
    np.testing.assert_allclose(np.asarray(bound(x)["z"]), np.asarray(want0["z"]), rtol=1e-6, atol=1e-6)  # v0's again
    v0["bias"] = v1["bias"]  # a container changed after binding: the bound call keeps the arrays bound
    np.testing.assert_allclose(np.asarray(bound(x)["y"]), np.asarray(want0["y"]), rtol=1e-6, atol=1e-6)
    assert len(h.programs) == 1 and bound._cache_size() == 1


def test_broadcasts_to_the_input_size_stay_per_call():
    """A (C,) bias broadcast to the image is more than MAX_GROWTH x its input: recomputed, not stored."""
    def f(v, x):
        return x + jnp.broadcast_to(v["bias"], x.shape)

    v = {"bias": jnp.arange(4.0)}
    h = hoisting.hoisted_jit(f)
    x = jnp.ones((3, 5, 4))
    np.testing.assert_array_equal(np.asarray(h(v, x)), np.asarray(x + jnp.arange(4.0)))
    (program,) = h.programs.values()
    assert program.num_hoisted == 0 and all(i is not None for i in program.res_from_var)


def test_new_variables_recompute_residuals_and_new_shapes_retrace():
    calls = collections.Counter()

    def f(v, x):
        calls["trace"] += 1
        return _bn_relu(v, x)["y"]

    h = hoisting.hoisted_jit(f)
    x = jnp.ones((2, 3, 8))
    v0, v1 = _variables(0), _variables(1)
    a = h(v0, x)
    b = h(v1, x)  # same shapes: no retrace, but the residuals are v1's
    np.testing.assert_allclose(np.asarray(b), np.asarray(jax.jit(f)(v1, x)), rtol=1e-6)
    assert not np.allclose(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(np.asarray(h(v0, x)), np.asarray(a), rtol=0)  # back to v0: its own values
    assert calls["trace"] == 2 and len(h.programs) == 1 and h._cache_size() == 1  # (one of them is jax.jit's)
    h(v0, jnp.ones((1, 3, 8)))
    assert len(h.programs) == 2 and h._cache_size() == 2


def test_calls_and_custom_derivatives_are_inlined_and_keyword_arguments_work():
    @jax.custom_vjp
    def scaled(w, x):
        return x * (w * 2.0)

    scaled.defvjp(lambda w, x: (scaled(w, x), None), lambda _, g: (g, g))

    @jax.jit
    def inner(w):
        return jnp.sin(w) + 1.0

    def f(v, x, *, shift):
        return scaled(inner(v["w"]), x) + shift

    v = {"w": jnp.linspace(0.0, 1.0, 6)}
    h = hoisting.hoisted_jit(f)
    x, shift = jnp.ones(6), jnp.float32(0.5)
    np.testing.assert_allclose(np.asarray(h(v, x, shift=shift)), np.asarray(f(v, x, shift=shift)), rtol=1e-6)
    (program,) = h.programs.values()
    names = {e.primitive.name for e in program.jaxpr.eqns}
    assert not names & {"jit", "pjit", "custom_vjp_call"}
    hoisted = {e.primitive.name for e, hh in zip(program.jaxpr.eqns, program.hoisted) if hh}
    assert {"sin", "add"} <= hoisted  # sin(w) + 1, and (w * 2) from inside the custom_vjp


@pytest.mark.parametrize("with_effects", [False, True])
def test_effects_are_never_hoisted(with_effects):
    seen = []

    def f(v, x):
        y = v["w"] * 3.0
        if with_effects:
            jax.debug.callback(lambda a: seen.append(float(a.sum())), y)
        return x + y

    h = hoisting.hoisted_jit(f)
    v, x = {"w": jnp.ones(3)}, jnp.zeros(3)
    h(v, x)
    h(v, x)
    jax.effects_barrier()
    assert len(seen) == (2 if with_effects else 0)  # the callback runs on every call, not once
