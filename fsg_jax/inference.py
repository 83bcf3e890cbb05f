"""Jitted FSG-Net inference: fixed-batch `Predictor`, cached support codes, grasp decoding.

Conventions
- Images are (H, W) with row v and column u; a grasp's pixel is (u, v) = (column, row) of the Q argmax.
- RGB inputs are raw 0..255 (query and supports); `normalize_rgb` applies upstream's ImageNet
  normalisation. Depth inputs are raw millimetres; the heads get `fsg_jax.models.fsgnet.normalize_depth`
  (depth_mm / 256, upstream's `NormalizeGrasp`), back-projection uses the raw depth.
- Angle: `num_angle_bins` (18) bins of 10° over [-π/2, π/2); the decoded angle is the centre of the argmax
  bin, -π/2 + (b + 0.5)·π/18. Width: bins of `width_bin_mm` (10 mm) from 0; centre (b + 0.5)·10 mm
  (15 bins cover [0, 150] mm). Caveat for the released upstream 16-bin Width head: it was trained on
  widths in *pixels* (10 px bins, >= 150 px -> bin 15: docs/fidelity.md, width in mm vs px), so with those weights the
  'width_mm' values are pixel openings and 'width_px' is not meaningful.
- Camera: `camera_k` is the 3x3 intrinsics *of the image given* (shift cx by the crop offset, e.g. 280 px
  for upstream's 721-wide validation crop). z = depth_mm/1000, x = (u - cx)·z/fx, y = (v - cy)·z/fy;
  width in pixels at the grasp's depth w_px = w_m·fx/z (NaN where depth is missing).
- The Q argmax runs over valid pixels: depth > 0 and the optional `valid_pixels` mask; a query with no
  valid pixel falls back to all pixels.

The Predictor compiles one program per (batch size, image size) and never recompiles across calls: a
partial batch is padded (repeating its last row) and carries a row-validity mask; larger inputs are cut
into batches. Its programs are plain `jax.jit` programs with the variables fixed at construction
(`BoundProgram`: the small vector variables travel as one packed array, so that a call passes ~150
arrays instead of ~640). `trace_counts` counts traces per program (tests assert it stays 1). First calls
compile: at 721 x 721 on 2 cores, ~44 s for the episode, support-encoding and cached-query programs
together (17 s before the Winograd convolutions of `models/winograd.py`). JAX's persistent compilation cache keeps them
across processes on the CPU too (`jax.config.update("jax_compilation_cache_dir", DIR)`; a Winograd
convolution's 0.5 s compile becomes a 0.06 s load).
"""

from __future__ import annotations

import collections
import functools
import math
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fsg_jax.data.bins import angle_bin_centres, width_bin_centres_mm
from fsg_jax.data.seeds import feature_grid_size, place_seed_points_batch
from fsg_jax.models.fewshot_common import normalize_rgb  # noqa: F401  (upstream's, re-exported)
from fsg_jax.models.fsgnet import normalize_depth
from fsg_jax.xla_options import RUN_FAST


def decode_maps(quality, angle_logits, width_logits, width_bin_mm: float = 10.0) -> dict:
    """Per-pixel maps: Q (B,H,W), angle of the argmax bin (rad) and width of the argmax bin (mm)."""
    centres_a = angle_bin_centres(angle_logits.shape[-1], xp=jnp)
    centres_w = width_bin_centres_mm(width_logits.shape[-1], width_bin_mm, xp=jnp)
    return {
        "quality": quality[..., 0].astype(jnp.float32),
        "angle_rad": centres_a[jnp.argmax(angle_logits, axis=-1)],
        "width_mm": centres_w[jnp.argmax(width_logits, axis=-1)],
    }


def decode_grasp(maps: Mapping[str, jnp.ndarray], depth_mm: jnp.ndarray, camera_k: jnp.ndarray,
                 valid_pixels: jnp.ndarray | None = None) -> dict:
    """The grasp of each image: argmax Q over valid pixels, its angle, width and 3-D point (camera frame).

    maps: `decode_maps` output (B,H,W each); depth_mm (B,H,W); camera_k (B,3,3); valid_pixels (B,H,W) bool.
    Returns (B,)-shaped 'u', 'v' (int32 column, row), 'quality', 'angle_rad', 'width_mm', 'width_px',
    'depth_m' and 'point_m' (B,3) = (x, y, z) in metres.
    """
    q = maps["quality"]
    b, h, w = q.shape
    valid = depth_mm > 0
    if valid_pixels is not None:
        valid = valid & valid_pixels
    any_valid = valid.reshape(b, -1).any(axis=1)[:, None, None]
    valid = jnp.where(any_valid, valid, True)
    flat = jnp.argmax(jnp.where(valid, q, -jnp.inf).reshape(b, -1), axis=1)
    v, u = flat // w, flat % w
    take = lambda m: m.reshape(b, -1)[jnp.arange(b), flat]  # noqa: E731
    z = take(depth_mm).astype(jnp.float32) / 1000.0
    fx, fy, cx, cy = camera_k[:, 0, 0], camera_k[:, 1, 1], camera_k[:, 0, 2], camera_k[:, 1, 2]
    has_z = z > 0
    width_mm = take(maps["width_mm"])
    return {
        "u": u.astype(jnp.int32),
        "v": v.astype(jnp.int32),
        "quality": take(q),
        "angle_rad": take(maps["angle_rad"]),
        "width_mm": width_mm,
        "width_px": jnp.where(has_z, (width_mm / 1000.0) * fx / jnp.where(has_z, z, 1.0), jnp.nan),
        "depth_m": z,
        "point_m": jnp.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1),
    }


# Variables of rank <= 1 with at most this many elements (BatchNorm scales, shifts and statistics, biases)
# travel packed, one array per dtype.
PACK_MAX = 4096


class BoundProgram:
    """``BoundProgram(fn, variables)(*args, **kwargs)`` == ``jax.jit(fn)(variables, *args, **kwargs)``.

    The variables are fixed at construction. Each argument of a jitted call costs its dispatch, so their
    small leaves (rank <= 1, at most `pack_max` elements: 485 of FSG-Net's 637) are concatenated once into
    one array per dtype, which the program slices back (the slices fuse into their consumers); the other
    leaves are passed as they are. The program computes what ``jax.jit(fn)`` does on the same values.
    """

    def __init__(self, fn: Callable, variables, compiler_options: dict | None = None, pack_max: int = PACK_MAX):
        leaves, tree = jax.tree.flatten(variables)
        groups: dict = {}
        for i, leaf in enumerate(leaves):
            if np.ndim(leaf) <= 1 and np.size(leaf) <= pack_max:
                groups.setdefault(np.dtype(leaf.dtype), []).append(i)
        packed_index = list(groups.values())
        packed = {i for idx in packed_index for i in idx}
        separate_index = [i for i in range(len(leaves)) if i not in packed]
        shapes = [tuple(np.shape(leaf)) for leaf in leaves]
        # concatenated on the host: building a Predictor compiles nothing
        self._packs = [jax.device_put(np.concatenate([np.ravel(np.asarray(leaves[i])) for i in idx]))
                       for idx in packed_index]
        self._separate = [leaves[i] for i in separate_index]

        def run(packs, separate, *args, **kwargs):
            flat = [None] * len(leaves)
            for idx, pack in zip(packed_index, packs):
                offset = 0
                for i in idx:
                    n = math.prod(shapes[i])
                    flat[i] = jax.lax.slice(pack, (offset,), (offset + n,)).reshape(shapes[i])
                    offset += n
            for i, leaf in zip(separate_index, separate):
                flat[i] = leaf
            return fn(jax.tree.unflatten(tree, flat), *args, **kwargs)

        self.jitted = jax.jit(run, compiler_options=compiler_options or None)

    @property
    def num_inputs(self) -> int:
        """Arrays a call passes for the variables."""
        return len(self._packs) + len(self._separate)

    def __call__(self, *args, **kwargs):
        return self.jitted(self._packs, self._separate, *args, **kwargs)

    def lower(self, *args, **kwargs) -> jax.stages.Lowered:
        """The program lowered for these arguments (``.compile().memory_analysis()``, ``.as_text()``)."""
        return self.jitted.lower(self._packs, self._separate, *args, **kwargs)

    def _cache_size(self) -> int:
        """Compiled programs (as ``jax.jit(...)._cache_size()``)."""
        return self.jitted._cache_size()


def _pad_rows(x: np.ndarray, batch: int) -> np.ndarray:
    """Pad axis 0 to `batch` by repeating the last row (finite values, unlike zeros for some inputs)."""
    n = x.shape[0]
    if n == batch:
        return x
    return np.concatenate([x, np.repeat(x[-1:], batch - n, axis=0)], axis=0)


class Predictor:
    """Fixed-batch jitted FSG-Net inference.

    >>> p = Predictor.from_config({'name': 'fsgnet', 'fss': 'asgnet'}, variables, batch_size=4)
    >>> code = p.encode_support(supports_rgb, support_masks, seeds)      # once per target
    >>> out = p.predict(query_rgb, query_depth_mm, code, camera_k)       # any number of queries
    >>> out['grasp']['u'], out['grasp']['angle_rad'], out['maps']['quality']

    Shapes: supports_rgb (K,H,W,3) 0..255, support_masks (K,H,W) {0,1}, seeds (K,5,2) int32 or None.
    Seeds left as None are computed here, on the host, for a few-shot module that uses them (ASGNet, which
    has `max_sp`): `place_seed_points` of each support mask on the stride-8 feature grid, with
    `seed_avg_sp_area` (upstream's 100) pixels of that grid per superpixel; other modules get zeros.
    query_rgb (n,H,W,3) 0..255, query_depth_mm
    (n,H,W), camera_k (3,3) or (n,3,3), valid_pixels (n,H,W) bool or None. The support code's leaves
    must have a leading batch axis (1 here; it is broadcast to the batch inside the program).
    Outputs are numpy, cut to n rows: 'maps' {'quality', 'angle_rad', 'width_mm', 'target_logit'} (n,H,W)
    and 'grasp' (see `decode_grasp`). `predict_episodes` runs the full episode with per-query supports.
    """

    def __init__(self, model, variables: Mapping[str, Any], batch_size: int, width_bin_mm: float = 10.0,
                 seed_avg_sp_area: int = 100):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.model = model
        self.seed_avg_sp_area = int(seed_avg_sp_area)
        self._variables = jax.device_put(dict(variables))
        self.batch_size = int(batch_size)
        self.width_bin_mm = float(width_bin_mm)
        self.trace_counts: collections.Counter = collections.Counter()
        # plain jax.jit programs with the variables fixed (`BoundProgram`)
        self._encode = BoundProgram(self._encode_fn, self._variables, compiler_options=RUN_FAST)
        self._predict = BoundProgram(self._predict_fn, self._variables, compiler_options=RUN_FAST)
        self._episode = BoundProgram(self._episode_fn, self._variables, compiler_options=RUN_FAST)

    @property
    def variables(self) -> dict:
        """The model variables on the device (fixed: the programs are bound to them; build a new Predictor
        for others)."""
        return self._variables

    @classmethod
    def from_config(cls, config: Mapping[str, Any], variables, batch_size: int, **kwargs) -> "Predictor":
        """`config` = {'name': 'fsgnet', **build overrides} (a dict or ConfigDict)."""
        from fsg_jax import models

        config = dict(config)
        name = config.pop("name", "fsgnet")
        if name != "fsgnet":
            raise ValueError(f"Predictor needs an 'fsgnet' model config, got name={name!r}")
        return cls(models.build(name, **config), variables, batch_size, **kwargs)

    # ---- traced programs (Python side effects run once per trace) ----
    def _outputs(self, out, depth_mm, camera_k, valid_pixels, row_valid):
        maps = decode_maps(out["quality"], out["angle"], out["width"], self.width_bin_mm)
        maps["target_logit"] = out["fss"][..., 1].astype(jnp.float32)
        grasp = decode_grasp(maps, depth_mm, camera_k, valid_pixels)
        # Padded rows are zeroed so nothing of them can leak into results.
        mask = lambda x: jnp.where(row_valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))  # noqa
        return {"maps": jax.tree.map(mask, maps), "grasp": jax.tree.map(mask, grasp)}

    def _encode_fn(self, variables, supports, masks, seeds):
        self.trace_counts["encode_support"] += 1
        return self.model.apply(variables, normalize_rgb(supports), masks, seeds, train=False,
                                method=self.model.encode_support)

    def _predict_fn(self, variables, rgb, depth_mm, code, camera_k, valid_pixels, row_valid):
        self.trace_counts["predict"] += 1
        b = rgb.shape[0]
        code = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape[1:]), code)
        out = self.model.apply(variables, normalize_rgb(rgb), normalize_depth(depth_mm)[..., None], code,
                               train=False, method=self.model.predict_with_support)
        return self._outputs(out, depth_mm, camera_k, valid_pixels, row_valid)

    def _episode_fn(self, variables, rgb, depth_mm, supports, masks, seeds, camera_k, valid_pixels, row_valid):
        self.trace_counts["episode"] += 1
        out = self.model.apply(variables, normalize_rgb(rgb), normalize_depth(depth_mm)[..., None],
                               normalize_rgb(supports), masks, seeds, train=False)
        return self._outputs(out, depth_mm, camera_k, valid_pixels, row_valid)

    # ---- host API ----
    @property
    def uses_seeds(self) -> bool:
        """Whether the few-shot module consumes superpixel seeds (ASGNet: it has `max_sp` slots)."""
        return getattr(getattr(self.model, "fss", None), "max_sp", None) is not None

    def seeds_for(self, support_masks) -> np.ndarray:
        """Seeds of (..., H, W) support masks: (..., max_sp, 2) int32 (`place_seed_points` for ASGNet on
        the (feature_grid_size(H), feature_grid_size(W)) grid, zeros for modules without seeds)."""
        masks = np.asarray(support_masks)
        if masks.ndim < 2:
            raise ValueError(f"support_masks must be (..., H, W), got shape {masks.shape}")
        if not self.uses_seeds:
            return np.zeros(masks.shape[:-2] + (5, 2), np.int32)
        grid = (feature_grid_size(masks.shape[-2]), feature_grid_size(masks.shape[-1]))
        return place_seed_points_batch(masks, grid, max_num_sp=int(self.model.fss.max_sp),
                                       avg_sp_area=self.seed_avg_sp_area)

    def encode_support(self, supports_rgb, support_masks, seeds=None):
        """Support code of one target from (K,H,W,3) RGB 0..255, (K,H,W) masks and (K,5,2) seeds (None:
        computed on the host, see `seeds_for`)."""
        supports = np.asarray(supports_rgb, np.float32)
        if supports.ndim != 4 or supports.shape[-1] != 3:
            raise ValueError(f"supports_rgb must be (K, H, W, 3), got {supports.shape}")
        masks = np.asarray(support_masks, np.float32)
        if masks.shape != supports.shape[:3]:
            raise ValueError(f"support_masks must be (K, H, W) = {supports.shape[:3]}, got {masks.shape}")
        seeds = self.seeds_for(masks) if seeds is None else np.asarray(seeds, np.int32)
        return self._encode(supports[None], masks[None], seeds[None])

    def predict(self, query_rgb, query_depth_mm, support_code, camera_k, valid_pixels=None) -> dict:
        """Q/A/W maps and the decoded grasp of each query, reusing a support code (see the class doc)."""
        program = functools.partial(self._predict, code=support_code)
        return self._batched(program, query_rgb, query_depth_mm, camera_k, valid_pixels, {})

    def predict_episodes(self, query_rgb, query_depth_mm, supports_rgb, support_masks, seeds, camera_k,
                         valid_pixels=None) -> dict:
        """Full episodes: per-query supports (n,K,H,W,3) 0..255, masks (n,K,H,W), seeds (n,K,5,2) or None
        (computed on the host, see `seeds_for`)."""
        masks = np.asarray(support_masks, np.float32)
        seeds = self.seeds_for(masks) if seeds is None else np.asarray(seeds, np.int32)
        per_row = {"supports": np.asarray(supports_rgb, np.float32), "masks": masks, "seeds": seeds}
        return self._batched(self._episode, query_rgb, query_depth_mm, camera_k, valid_pixels, per_row)

    def _batched(self, program, query_rgb, query_depth_mm, camera_k, valid_pixels, per_row: dict) -> dict:
        rgb = np.asarray(query_rgb, np.float32)
        depth = np.asarray(query_depth_mm, np.float32)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:3]:
            raise ValueError(f"query_rgb must be (n,H,W,3) and query_depth_mm (n,H,W); got {rgb.shape}, "
                             f"{depth.shape}")
        n = rgb.shape[0]
        k = np.asarray(camera_k, np.float32)
        k = np.broadcast_to(k, (n, 3, 3)) if k.shape == (3, 3) else k
        if k.shape != (n, 3, 3):
            raise ValueError(f"camera_k must be (3,3) or (n,3,3), got {np.shape(camera_k)}")
        vp = np.ones(depth.shape, bool) if valid_pixels is None else np.asarray(valid_pixels, bool)
        rows = {"rgb": rgb, "depth_mm": depth, "camera_k": k, "valid_pixels": vp, **per_row}
        results = []
        for start in range(0, n, self.batch_size):
            m = min(self.batch_size, n - start)
            batch = {name: _pad_rows(x[start:start + m], self.batch_size) for name, x in rows.items()}
            out = program(row_valid=np.arange(self.batch_size) < m, **batch)
            results.append(jax.tree.map(lambda x: np.asarray(x)[:m], out))
        return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *results)
