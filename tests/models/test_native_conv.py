"""The native 3x3 convolutions (`fsg_jax/native/conv3x3.cc` via `fsg_jax.models.cpu.native_conv`) against a
float64 direct sum written out here, their gradients against the same sums, the dispatch rule, and the
failure paths (no compiler, a missing or stale library: XLA's convolutions, one warning, nothing compiled or
left in the cache)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from fsg_jax import native  # noqa: E402
from fsg_jax.models.cpu import conv_dispatch, native_conv, winograd  # noqa: E402

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native kernels unavailable: {native.status()}")


def direct_sum(x, w):
    """out[n,h,w,o] = sum_{i,j,c} xpad[n,h+i,w+j,c] w[i,j,c,o] in float64, zero padding 1."""
    x, w = np.asarray(x, np.float64), np.asarray(w, np.float64)
    n, h, wd, _ = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return sum(np.einsum("nhwc,co->nhwo", xp[:, i:i + h, j:j + wd], w[i, j]) for i in range(3) for j in range(3))


def input_grad_sum(w, g):
    """dx[n,h,w,c] = sum_{i,j,o} gpad[n,h+2-i,w+2-j,o] w[i,j,c,o] (the adjoint of `direct_sum`)."""
    g, w = np.asarray(g, np.float64), np.asarray(w, np.float64)
    n, h, wd, _ = g.shape
    gp = np.pad(g, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return sum(np.einsum("nhwo,co->nhwc", gp[:, 2 - i:2 - i + h, 2 - j:2 - j + wd], w[i, j])
               for i in range(3) for j in range(3))


def kernel_grad_sum(x, g):
    """dw[i,j,c,o] = sum_{n,h,w} xpad[n,h+i,w+j,c] g[n,h,w,o]."""
    x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)
    n, h, wd, _ = x.shape
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    return np.stack([np.stack([np.einsum("nhwc,nhwo->co", xp[:, i:i + h, j:j + wd], g) for j in range(3)])
                     for i in range(3)])


def rel_l2(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


# (N, H, W, Cin, Cout): every register-block width (4; 8, 16, 24, 32 and groups of 32 beyond), images
# narrower than a pixel block (1, 2, 5 px), odd sides, one input channel, input channels that are not a
# multiple of any block.
SHAPES = [(2, 7, 9, 3, 8), (1, 1, 1, 8, 4), (3, 5, 17, 16, 16), (2, 13, 2, 5, 24), (1, 20, 21, 32, 32),
          (2, 9, 9, 64, 8), (1, 6, 11, 1, 40), (1, 4, 33, 12, 64), (2, 3, 5, 7, 4),
          # output channels the kernels do not produce, run zero-padded (6 -> 8, 2 -> 4, 12 -> 16, 1 -> 4)
          (2, 11, 10, 12, 6), (1, 8, 9, 6, 2), (2, 5, 6, 4, 12), (1, 7, 7, 5, 1)]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_forward_and_gradients_equal_float64_sums(shape):
    n, h, wd, cin, cout = shape
    rng = np.random.default_rng(sum(shape))
    x = rng.standard_normal((n, h, wd, cin)).astype(np.float32)
    w = rng.standard_normal((3, 3, cin, cout)).astype(np.float32)
    g = rng.standard_normal((n, h, wd, cout)).astype(np.float32)
    y = jax.jit(native_conv.conv3x3)(x, w)
    assert rel_l2(y, direct_sum(x, w)) < 1e-6
    dx, dw = jax.jit(jax.grad(lambda a, b: jnp.sum(native_conv.conv3x3(a, b) * g), (0, 1)))(x, w)
    assert rel_l2(dw, kernel_grad_sum(x, g)) < 2e-6
    assert rel_l2(dx, input_grad_sum(w, g)) < 1e-6


def test_the_calls_are_the_native_ones_and_repeat_bit_for_bit():
    """The jitted gradient contains the two custom calls (not XLA convolutions), and repeated calls give
    identical bits (the kernel gradient's partial sums are added in a fixed order)."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 40, 37, 8)).astype(np.float32)
    w = rng.standard_normal((3, 3, 8, 16)).astype(np.float32)
    grad = jax.jit(jax.grad(lambda a, b: jnp.sum(native_conv.conv3x3(a, b) ** 2), (0, 1)))
    hlo = grad.lower(x, w).compile().as_text()
    assert "fsg_conv3x3_fwd" in hlo and "fsg_conv3x3_dw" in hlo and "convolution(" not in hlo
    first, second = grad(x, w), grad(x, w)
    for a, b in zip(first, second):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_layers_send_only_what_pays_to_the_native_kernels():
    def calls(xs, ws, strides=(1, 1), padding=((1, 1), (1, 1)), dilation=(1, 1), dtype=jnp.float32):
        """(native forward pass?, native kernel gradient?) of `conv_dispatch.conv_general_dilated`."""
        x, w = jnp.zeros(xs, dtype), jnp.zeros(ws, dtype)
        dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
        f = lambda a, b: conv_dispatch.conv_general_dilated(a, b, strides, padding,  # noqa: E731
                                                            rhs_dilation=dilation, dimension_numbers=dn)
        fwd = jax.jit(f).lower(x, w).as_text()
        grad = jax.jit(jax.grad(lambda a, b: f(a, b).sum(), (0, 1))).lower(x, w).as_text()
        return "fsg_conv3x3_fwd" in fwd, "fsg_conv3x3_dw" in grad

    assert calls((1, 16, 16, 1), (3, 3, 1, 8)) == (True, True)  # before the few-channel multiply-adds
    assert calls((2, 16, 16, 16), (3, 3, 16, 64)) == (True, True)
    assert calls((1, 2, 2, 8), (3, 3, 8, 8)) == (True, True)  # before the matmul of inputs < the kernel
    assert calls((1, 2, 2, 16), (3, 3, 16, 128)) == (False, False)  # ... unless its forward would be XLA's
    assert calls((1, 16, 16, 8), (3, 3, 8, 5)) == (True, True)  # 5 channels: zero-padded to 8
    # more than MAX_FORWARD_CHANNELS out (too few pixels for Winograd): XLA's forward, native gradients
    assert calls((1, 8, 8, 16), (3, 3, 16, 128)) == (False, True)
    assert not winograd.applies(jnp.zeros((1, 8, 8, 16)), jnp.zeros((3, 3, 16, 128)), (1, 1), native_conv.SAME,
                                (1, 1))
    assert calls((1, 16, 16, 8), (3, 3, 8, 8), strides=(2, 2)) == (False, False)
    assert calls((1, 16, 16, 8), (3, 3, 8, 8), dilation=(2, 2), padding=((2, 2), (2, 2))) == (False, False)
    assert calls((1, 16, 16, 8), (3, 3, 8, 8), padding=((0, 0), (0, 0))) == (False, False)
    assert calls((1, 16, 16, 8), (5, 5, 8, 8), padding=((2, 2), (2, 2))) == (False, False)
    assert calls((1, 16, 16, 8), (3, 3, 8, 8), dtype=jnp.bfloat16) == (False, False)


def test_winograd_convolution_gradient_uses_native_kernel_gradient_and_winograd_input_gradient():
    """A 64-channel convolution: forward and dx by Winograd (the transposed convolution of g), dw native;
    both gradients equal the float64 sums."""
    rng = np.random.default_rng(3)
    x = rng.standard_normal((1, 36, 36, 64)).astype(np.float32)
    w = (rng.standard_normal((3, 3, 64, 64)) / 24).astype(np.float32)
    g = rng.standard_normal((1, 36, 36, 64)).astype(np.float32)
    assert winograd.applies(x, w, (1, 1), native_conv.SAME, (1, 1))
    f = jax.jit(jax.grad(lambda a, b: jnp.sum(winograd.conv3x3(a, b, native_conv.SAME, 1) * g), (0, 1)))
    hlo = f.lower(x, w).as_text()
    # dw native; forward and dx both Winograd's (dots, no convolution op, no native forward call)
    assert "fsg_conv3x3_dw" in hlo and "fsg_conv3x3_fwd" not in hlo and "stablehlo.convolution" not in hlo
    dx, dw = f(x, w)
    assert rel_l2(dx, input_grad_sum(w, g)) < 4e-6
    assert rel_l2(dw, kernel_grad_sum(x, g)) < 2e-6


def test_without_a_compiler_everything_is_xla_with_one_warning_and_an_empty_cache(tmp_path):
    code = textwrap.dedent("""
        import warnings, numpy as np, jax, jax.numpy as jnp
        from fsg_jax import native
        from fsg_jax.models.cpu import native_conv
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ok = native.available(); native.available()
        assert not ok, native.status()
        assert len(caught) == 1 and "unavailable" in str(caught[0].message), [str(c.message) for c in caught]
        x = np.ones((1, 5, 5, 8), np.float32); w = np.ones((3, 3, 8, 8), np.float32)
        assert not native_conv.applies(x, w, (1, 1), native_conv.SAME, (1, 1))
        y = native_conv.conv3x3(x, w)  # called directly: XLA's convolution
        assert float(y[0, 2, 2, 0]) == 72.0 and float(y[0, 0, 0, 0]) == 32.0
        print("REASON", native.status())
    """)
    env = dict(os.environ, CXX=str(tmp_path / "no-such-compiler"), FSG_JAX_CACHE=str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "no C++ compiler" in out.stdout
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").iterdir())


def test_a_missing_or_stale_library_is_xla_with_one_warning_and_nothing_is_compiled(tmp_path):
    """At run time only the library built for this source, compiler and JAX is loaded: another one in the
    cache (here: stale, with another key) is ignored, nothing is compiled while tracing, and the traced
    program holds XLA's convolutions."""
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "conv3x3-0123456789abcdef.so").write_bytes(b"stale")
    code = textwrap.dedent("""
        import warnings, numpy as np, jax
        from fsg_jax import native
        from fsg_jax.models.cpu import conv_dispatch
        x = np.ones((1, 16, 16, 8), np.float32); w = np.ones((3, 3, 8, 8), np.float32)
        f = lambda a, b: conv_dispatch.conv_general_dilated(a, b, (1, 1), ((1, 1), (1, 1)),
                                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            grad = jax.jit(jax.grad(lambda a, b: f(a, b).sum(), (0, 1)))
            text = grad.lower(x, w).as_text(); grad(x, w); native.available()
        assert len(caught) == 1 and "python -m fsg_jax.native" in str(caught[0].message), [str(c.message) for c in caught]
        assert "fsg_conv3x3" not in text and "stablehlo.convolution" in text
    """)
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, FSG_JAX_CACHE=str(cache)),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "compiling" not in out.stderr
    assert [p.name for p in cache.iterdir()] == ["conv3x3-0123456789abcdef.so"]


def test_a_failing_compile_names_the_source_and_leaves_no_partial_library(tmp_path):
    fake = tmp_path / "fake-cxx"
    fake.write_text("#!/bin/sh\n[ \"$1\" = --version ] && { echo fake 1.0; exit 0; }\necho 'boom' >&2\nexit 1\n")
    fake.chmod(0o755)
    with pytest.raises(RuntimeError, match="conv3x3.cc.*boom|boom"):
        native.build(str(fake), tmp_path / "lib.so")
    assert [p.name for p in tmp_path.iterdir()] == ["fake-cxx"]


def test_env_switch_turns_the_kernels_off_silently():
    code = textwrap.dedent("""
        import warnings
        from fsg_jax import native
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert not native.available()
        assert not caught and native.status() == "FSG_JAX_NATIVE=0", native.status()
    """)
    out = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, FSG_JAX_NATIVE="0"),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
