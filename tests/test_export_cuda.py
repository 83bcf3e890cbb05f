"""Programs lowered for a GPU are plain XLA: exported for CUDA (`jax.export`, which needs no GPU and compiles
nothing), every convolution layer of every module is one `stablehlo.convolution` and no custom call of
ours (the native CPU kernels) appears; the CPU rewrites of `fsg_jax.models.cpu` are only in the
CPU lowering. Shapes only (`jax.eval_shape`), so no variable is ever computed."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import flax.linen as nn  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from fsg_jax import models, native  # noqa: E402
from fsg_jax.models import cpu as models_cpu  # noqa: E402
from fsg_jax.models.conv_transpose import ConvTranspose2d  # noqa: E402

OURS = tuple(native.TARGETS)
TINY_TRUNK = dict(layers=(1, 1, 1, 1), width=8, stem_width=8, reduce_dim=16)
S = 57  # few-shot sides: (S - 1) % 8 == 0, an 8 px feature grid for the 1, 1/2, 1/4, 1/8 bins


def f32(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


def i32(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.int32)


def _episode(k=2, max_sp=5, seeds=True):
    args = (f32(1, S, S, 3), f32(1, k, S, S, 3), f32(1, k, S, S))
    return args + ((i32(1, k, max_sp, 2),) if seeds else ())


# name -> (build overrides, input shapes[, apply keywords]); the few-shot modules with their auxiliary
# classifiers' outputs, so that every layer's result is used (XLA drops unused ones)
AUX = {"return_aux": True}
MODULES = {
    "backbone": (dict(filters=(4, 4, 4, 4, 4), internal_size=16), (f32(1, 33, 33, 1),)),
    "angle": (dict(filters=(4, 8, 8, 16, 16)), (f32(1, 33, 33, 1), f32(1, 33, 33, 2))),
    "width": (dict(filters=(4, 4, 4, 4, 4)), (f32(1, 33, 33, 1), f32(1, 33, 33, 2))),
    "quality": (dict(filters=(4, 4, 4), internal_size=16), (f32(1, 33, 33, 2), f32(1, 33, 33, 2))),
    "asgnet": (dict(TINY_TRUNK, build_layer4=False), _episode(), AUX),
    "pfenet": (TINY_TRUNK, _episode(seeds=False), AUX),
    "scl": (TINY_TRUNK, _episode(k=1, seeds=False), AUX),  # (its aux outputs need one shot)
    "prototype_fss": (dict(filters=8), _episode(seeds=False)),
    "ggcnn": ({}, (f32(1, 33, 33, 1),)),
    "ggcnn2": ({}, (f32(1, 33, 33, 1),)),
    "grconvnet": (dict(filters=4), (f32(1, 32, 32, 4),)),
}


# layers called in eval whose outputs nothing uses (XLA drops them): SCL's first support pass's auxiliary
# classifiers (4 bins x 2 convolutions), whose logits feed only the training loss
UNUSED_IN_EVAL = {"scl": 8}


def convolutions(text: str) -> int:
    return len(re.findall(r"\bstablehlo\.convolution\b", text))


def custom_call_targets(text: str) -> set:
    return set(re.findall(r'stablehlo\.custom_call @([\w.]+)', text)) | set(
        re.findall(r'call_target_name = "([\w.]+)"', text))


def conv_calls(fn, *args) -> list:
    """The paths of the convolution layers `fn(*args)` calls, in order (a shared layer called twice is
    there twice): counted from the modules called while tracing, not from any lowered program."""
    calls = []

    def count(next_fun, a, kw, context):
        if context.method_name == "__call__" and isinstance(context.module, (nn.Conv, ConvTranspose2d)):
            calls.append(context.module.path)
        return next_fun(*a, **kw)

    with nn.intercept_methods(count):
        jax.eval_shape(lambda *a: fn(*a), *args)  # a fresh function: a cached trace would call nothing
    return calls


def conv_layer_calls(module, variables, *args, **kwargs) -> tuple[int, int]:
    """(convolution layer calls of one apply, 4-D kernels in `variables`); every kernel is a layer called."""
    calls = conv_calls(lambda v, *x: module.apply(v, *x, **kwargs), variables, *args)
    kernels = [x for x in jax.tree_util.tree_leaves(variables["params"]) if len(x.shape) == 4]
    assert len(set(calls)) == len(kernels), (len(set(calls)), len(kernels))
    return len(calls), len(kernels)


def export(fn, *args, platform="cuda"):
    """The StableHLO text of jit(fn) lowered for `platform` ('cpu': this process's lowering; `jax.export`
    refuses to serialise the native kernels' custom calls)."""
    if platform == "cpu":
        return jax.jit(fn).lower(*args).as_text()
    return jax.export.export(jax.jit(fn), platforms=(platform,))(*args).mlir_module()


@pytest.mark.parametrize("name", sorted(MODULES))
def test_inference_program_for_cuda_is_one_convolution_per_layer_and_no_custom_call(name):
    overrides, args, *kwargs = MODULES[name]
    kwargs = kwargs[0] if kwargs else {}
    module = models.build(name, **overrides)
    variables = jax.eval_shape(lambda k, *x: module.init(k, *x), jax.random.PRNGKey(0), *args)
    calls, _ = conv_layer_calls(module, variables, *args, **kwargs)
    text = export(lambda v, *x: module.apply(v, *x, **kwargs), variables, *args)
    assert convolutions(text) == calls - UNUSED_IN_EVAL.get(name, 0)
    assert not custom_call_targets(text), custom_call_targets(text)


def test_the_cpu_program_of_the_same_module_holds_the_rewrites():
    """The contrast that makes the test above mean something: lowered for the CPU, the Angle head's few-
    channel convolutions are multiply-adds or native calls, not convolutions."""
    overrides, args = MODULES["angle"]
    module = models.build("angle", **overrides)
    variables = jax.eval_shape(lambda k, *x: module.init(k, *x), jax.random.PRNGKey(0), *args)
    calls, _ = conv_layer_calls(module, variables, *args)
    text = export(lambda v, *x: module.apply(v, *x), variables, *args, platform="cpu")
    assert convolutions(text) < calls
    if native.available():
        assert custom_call_targets(text) & set(OURS)


def test_large_image_asgnet_batch_is_one_batched_program_for_cuda():
    """ASGNet's eval trunk loops over images only on the CPU (`models.cpu.map_images`)."""
    side = int(np.ceil(np.sqrt(models_cpu.PER_IMAGE_MIN_PIXELS) / 8)) * 8 + 1
    module = models.build("asgnet", **TINY_TRUNK, build_layer4=False)
    args = (f32(1, side, side, 3), f32(1, 2, side, side, 3), f32(1, 2, side, side), i32(1, 2, 5, 2))
    variables = jax.eval_shape(lambda k, *x: module.init(k, *x), jax.random.PRNGKey(0), *args)
    cuda = export(lambda v, *x: module.apply(v, *x, **AUX), variables, *args)
    cpu = export(lambda v, *x: module.apply(v, *x, **AUX), variables, *args, platform="cpu")
    # (counted on small images: tracing the per-image branch as well would count the trunk twice)
    calls, _ = conv_layer_calls(module, variables, *MODULES["asgnet"][1], **AUX)
    assert convolutions(cuda) == calls and not custom_call_targets(cuda)
    # the CPU runs the trunk in a loop over the 3 images (query and 2 shots): one more while loop
    assert cpu.count("stablehlo.while") > cuda.count("stablehlo.while")


# ------------------------------------------------------------------------------------------ train steps
TINY_EXPERIMENT = os.path.join(os.path.dirname(__file__), "train", "tiny_experiment.py")
TINY_ASGNET = ["--config.model.fss_name=asgnet", "--config.data.image_size=57",
               "--config.model.fss={'layers': [1, 1, 1, 1], 'width': 8, 'stem_width': 8, 'reduce_dim': 16, "
               "'build_layer4': False}"]


def _train_step_and_shapes(stage_name: str, *overrides):
    from fsg_jax.train import partition, trainer
    from fsg_jax.train.config import load_config
    from fsg_jax.train.stages import get_stage, mark_frozen_trunk

    config = load_config(f"{TINY_EXPERIMENT}:{stage_name}", list(overrides))
    stage = get_stage(stage_name)
    built = trainer.build_models(config, stage)
    d = config.data
    variables = trainer.init_variables(built, config, abstract=True)
    mask, train_modules = trainer.freeze(config, stage, variables)
    built = mark_frozen_trunk(built, mask)
    tv, frozen = partition.split(variables, mask)
    tx = trainer.make_optimizer(config.optimizer, 100)
    state = {"vars": tv, "opt": jax.eval_shape(tx.init, partition.params_of(tv)), "step": i32()}
    step, _ = trainer.make_steps(stage, built, tx, train_modules, trainer.loss_config(config), 0)
    b, s, k = config.train.batch_size, d.image_size, d.shots
    u8 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.uint8)  # noqa: E731
    batch = {"query_rgb": u8(b, s, s, 3), "query_depth_mm": f32(b, s, s), "fss_label": u8(b, s, s),
             "grasp": u8(b, s, s), "angle": u8(b, s, s), "width": u8(b, s, s), "quality": f32(b, s, s),
             "supports": u8(b, k, s, s, 3), "support_masks": u8(b, k, s, s), "seeds": i32(b, k, d.max_sp, 2)}
    return step, (state, frozen, batch)


@pytest.mark.parametrize("stage,overrides", [("angle", ()), ("fss", TINY_ASGNET)], ids=["angle", "fss_asgnet"])
def test_train_step_for_cuda_has_only_xla_convolutions(stage, overrides):
    """The jitted train step (loss, its gradient through every convolution, optimizer update) exported for
    CUDA: convolutions for the forward passes and the gradients, no custom call;
    for the CPU the same step holds the rewrites."""
    step, args = _train_step_and_shapes(stage, *overrides)
    cuda = jax.export.export(step, platforms=("cuda",))(*args).mlir_module()
    assert not custom_call_targets(cuda) & set(OURS) and not custom_call_targets(cuda), custom_call_targets(cuda)
    cpu = step.lower(*args).as_text()
    # forward + two gradients per trained layer on the GPU; the CPU rewrites replace some of them
    assert convolutions(cuda) > convolutions(cpu)
    if native.available():
        assert custom_call_targets(cpu) & set(OURS)


def _convolution_results(text: str) -> list[str]:
    """The result type of every `stablehlo.convolution` of `text` (e.g. 'tensor<4x16x16x4xbf16>')."""
    return [line.rsplit("->", 1)[-1].split(" loc(")[0].strip() for line in text.splitlines()
            if re.search(r"\bstablehlo\.convolution\b", line)]


def test_bfloat16_train_step_for_cuda_is_plain_xla_in_bfloat16():
    """`train.compute_dtype=bfloat16`: the Angle step exported for CUDA has the float32 step's convolutions,
    every one (forward and both gradients) in bfloat16, and no custom call (measured the same for the tiny
    ASGNet fss step: 77 convolutions)."""
    f32 = jax.export.export(_train_step_and_shapes("angle")[0], platforms=("cuda",))
    step, args = _train_step_and_shapes("angle", "--config.train.compute_dtype=bfloat16")
    cuda = jax.export.export(step, platforms=("cuda",))(*args).mlir_module()
    assert not custom_call_targets(cuda), custom_call_targets(cuda)
    results = _convolution_results(cuda)
    assert len(results) == convolutions(f32(*args).mlir_module()) and all(r.endswith("xbf16>") for r in results)


# ------------------------------------------------------------------------------------- the Predictor
def test_predictor_programs_for_cuda_have_only_xla_convolutions():
    """The Predictor's episode, support-encoding and cached-query programs (a tiny FSG-Net with ASGNet)
    exported for CUDA: one convolution per layer call whose result is used (FSG-Net drops ASGNet's four
    auxiliary classifiers, 2 convolutions each), no custom call."""
    from fsg_jax.inference import Predictor

    fsg = models.build("fsgnet", fss_name="asgnet", fss=dict(TINY_TRUNK, build_layer4=False), internal_size=16,
                       backbone={"filters": (4, 4, 4, 4, 4)}, angle={"filters": (4, 4, 4, 4, 4)},
                       width={"filters": (4, 4, 4, 4, 4)}, quality={"filters": (4, 4, 4)})
    b, k, s = 1, 2, S
    rgb, depth = f32(b, s, s, 3), f32(b, s, s)
    supports, masks, seeds = f32(b, k, s, s, 3), f32(b, k, s, s), i32(b, k, 5, 2)
    batch = {"query_rgb": rgb, "query_depth_mm": depth, "supports": supports, "support_masks": masks, "seeds": seeds}
    shapes = jax.eval_shape(lambda key, *x: fsg.init(key, *x), jax.random.PRNGKey(0), rgb, f32(b, s, s, 1),
                            supports, masks, seeds)
    variables = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), shapes)
    predictor = Predictor(fsg, variables, batch_size=b)
    code = jax.eval_shape(predictor._encode_fn, variables, supports, masks, seeds)
    unused_aux = 8
    for fn, args, unused in ((predictor._episode_fn, (batch,), unused_aux),
                             (predictor._encode_fn, (supports, masks, seeds), 0),
                             (predictor._predict_fn, (rgb, depth, code), unused_aux)):
        text = export(fn, variables, *args)
        assert convolutions(text) == len(conv_calls(fn, variables, *args)) - unused, fn.__name__
        assert not custom_call_targets(text), (fn.__name__, custom_call_targets(text))
