"""`Predictor`: the device program of each model kind (maps), then the host decoder of `fsg_jax.data.decode`.

Programs. `maps_fn(kind, modules)` is the one traced function of a kind, (variables, episode batch) ->
maps, with raw inputs (RGB 0..255, depth in mm; `normalize_rgb` / `normalize_depth` run inside):

* ``fsgnet``: 'score' = 'quality' = the Quality map Q; 'angle_rad' / 'width_mm' = centres of the Angle /
  Width heads' argmax bins ('width_px' instead for a Width head in px, upstream's released layout:
  `Width.unit`, `fsg_jax.data.bins`); 'graspable' = softmax(backbone)[1]; 'fss_fg' = the few-shot foreground
  probability, 'fss_mask' = its argmax == target.
* ``backbone_fss``: the same without Quality; 'score' = 'graspable' restricted to the few-shot mask.
* ``ggcnn_fss`` / ``grconvnet_fss``: the class-agnostic GG-CNN / GR-ConvNet maps (inputs and resize:
  `fsg_jax.models.baseline_maps`, shared with their training stages), post-processed on the host as
  published (`baseline_maps.post_process`, Gaussian-smoothed Q / angle / width), then the smoothed Q
  restricted to the few-shot mask.
* ``fss``: the few-shot module alone; 'score' = foreground probability, no grasp heads.

"Restricted to the mask" (`mask_score`): pixels outside it get -inf; when the few-shot mask is empty the
map is weighted by the foreground probability instead (the argmax still prefers the likeliest target).

FSG-Net's support code (`encode_support`) and cached query (`predict`) reuse it: the query's maps are
`head_maps` of `FSGNet.predict_with_support`, the ones the full episode gives.

Compilation. ``program=fast_program`` (the default): `BoundProgram` with `RUN_FAST`, one program per
(batch size, image size); a partial batch is padded (repeating its last row), larger inputs are cut into
batches. ``program=plain_program``: ``jax.jit(fn)(variables, ...)`` with default options, shared by every
Predictor of the same kind and module configs — the evaluation's programs, with which Table II, `fsg-jax
predict` and the simulated trials are computed.
"""

from __future__ import annotations

import collections
import functools
import math
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fsg_jax import models as models_lib
from fsg_jax.data.bins import angle_bin_centres, width_bin_centres
from fsg_jax.data.decode import (ViewGeometry, decode_grasp, query_view, support_seeds, support_views,
                                 upstream_border_px, width_map_key)
from fsg_jax.data.seeds import SEED_AVG_SP_AREA
from fsg_jax.models import MODULES_OF_KIND
from fsg_jax.models.baseline_maps import baseline_inputs, post_process, resize_grasp_maps
from fsg_jax.models.fewshot_common import normalize_rgb
from fsg_jax.models.fsgnet import FSGNet, normalize_depth
from fsg_jax.models.variables import module_variables
from fsg_jax.xla_options import RUN_FAST

BATCH_KEYS = ("query_rgb", "query_depth_mm", "supports", "support_masks", "seeds")
FSS_WIDTH_MM = 50.0  # the fss kind has no Width head: a constant width keeps its grasp records well formed


# ------------------------------------------------------------------------------------------ the maps


def softmax(xp, x):
    e = xp.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def mask_score(xp, q, fss_logits):
    """(score, foreground probability, mask): `q` restricted to the few-shot mask (see the module doc)."""
    fg = softmax(xp, fss_logits)[..., 1]
    mask = xp.argmax(fss_logits, -1) == 1
    has = mask.reshape(mask.shape[0], -1).any(axis=1)[:, None, None]
    return xp.where(has, xp.where(mask, q, -xp.inf), q * fg), fg, mask


def head_maps(kind: str, o: Mapping[str, jnp.ndarray], width_unit: str = "mm") -> dict:
    """Maps of an FSG-Net kind ('fsgnet', 'backbone_fss') from `FSGNet` outputs (see the module doc), the
    width map in the Width head's `width_unit`."""
    fss = o["fss"].astype(jnp.float32)
    graspable = softmax(jnp, o["backbone"].astype(jnp.float32))[..., 1]
    width = width_bin_centres(o["width"].shape[-1], width_unit, xp=jnp)[jnp.argmax(o["width"], -1)]
    out = {"angle_rad": angle_bin_centres(o["angle"].shape[-1], xp=jnp)[jnp.argmax(o["angle"], -1)],
           width_map_key(width_unit): width, "graspable": graspable}
    if kind == "fsgnet":
        q = o["quality"][..., 0].astype(jnp.float32)
        return {**out, "quality": q, "score": q, "fss_fg": softmax(jnp, fss)[..., 1],
                "fss_mask": jnp.argmax(fss, -1) == 1}
    score, fg, mask = mask_score(jnp, graspable, fss)
    return {**out, "quality": graspable, "score": score, "fss_fg": fg, "fss_mask": mask}


def maps_fn(kind: str, modules: Mapping[str, Any]) -> Callable:
    """The traced function (variables, batch) -> maps of `kind` (a baseline kind's maps are raw: pos / cos /
    sin / width and 'fss_logits', finished on the host by `baseline_maps_of`)."""

    def fss_inputs(batch):
        return (normalize_rgb(batch["query_rgb"]), normalize_rgb(batch["supports"]), batch["support_masks"],
                batch["seeds"])

    def fn(vs, batch):
        if kind in ("fsgnet", "backbone_fss"):
            net = FSGNet(**{m: modules[m] for m in MODULES_OF_KIND[kind]})
            depth = normalize_depth(batch["query_depth_mm"].astype(jnp.float32))[..., None]
            rgb, supports, masks, seeds = fss_inputs(batch)
            return head_maps(kind, net.apply(vs, rgb, depth, supports, masks, seeds, train=False), net.width.unit)
        fss = modules["fss"].apply(module_variables(vs, "fss"), *fss_inputs(batch), train=False).astype(jnp.float32)
        if kind == "fss":
            fg = softmax(jnp, fss)[..., 1]
            zero = jnp.zeros_like(fg)
            return {"score": fg, "fss_fg": fg, "fss_mask": jnp.argmax(fss, -1) == 1, "angle_rad": zero,
                    "width_mm": zero + FSS_WIDTH_MM}
        net = kind[:-len("_fss")]  # the same inputs and resize as its training stage
        x = baseline_inputs(batch["query_depth_mm"], batch["query_rgb"], net)
        raw = resize_grasp_maps(modules[net].apply(module_variables(vs, net), x, train=False), x.shape[1:3])
        return {**raw, "fss_logits": fss}

    return fn


def baseline_maps_of(raw: Mapping[str, np.ndarray]) -> dict:
    """A baseline's raw resized maps pos / cos / sin / width (B, H, W) and the few-shot logits -> its maps:
    upstream's post-processing per image (`post_process`; the width map is width / 150 in mm here, as it is
    opening / 150 in px there), then the smoothed Q restricted to the few-shot mask."""
    q, angle, width = (np.stack(m).astype(np.float32) for m in zip(*(
        post_process(*maps) for maps in zip(raw["pos"], raw["cos"], raw["sin"], raw["width"]))))
    score, fg, mask = mask_score(np, q, np.asarray(raw["fss_logits"], np.float32))
    return {"quality": q, "angle_rad": angle, "width_mm": width, "score": score.astype(np.float32),
            "fss_fg": fg.astype(np.float32), "fss_mask": mask}


# ------------------------------------------------------------------------------------------ programs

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


def fast_program(fn: Callable, variables, key=None) -> Callable:
    """The Python API's programs: `BoundProgram` with `RUN_FAST` (`key` unused)."""
    return BoundProgram(fn, variables, compiler_options=RUN_FAST)


class PlainProgram:
    """``jax.jit(fn)(variables, ...)`` with default compiler options, one jitted function per `key` (kind,
    program, module configs) shared across Predictors, so the rows of one evaluation compile once."""

    _shared: dict = {}

    def __init__(self, fn: Callable, variables, key=None):
        self.jitted = jax.jit(fn) if key is None else PlainProgram._shared.setdefault(key, jax.jit(fn))
        self.variables = variables

    def __call__(self, *args, **kwargs):
        return self.jitted(self.variables, *args, **kwargs)

    def lower(self, *args, **kwargs) -> jax.stages.Lowered:
        return self.jitted.lower(self.variables, *args, **kwargs)

    def _cache_size(self) -> int:
        return self.jitted._cache_size()


def plain_program(fn: Callable, variables, key=None) -> PlainProgram:
    """The evaluation's programs (`PlainProgram`): what `fsg-jax tables`, `predict` and `sim-trials` run."""
    return PlainProgram(fn, variables, key)


def _pad_rows(x: np.ndarray, batch: int) -> np.ndarray:
    """Pad axis 0 to `batch` by repeating the last row (finite values, unlike zeros for some inputs)."""
    n = x.shape[0]
    if n == batch:
        return x
    return np.concatenate([x, np.repeat(x[-1:], batch - n, axis=0)], axis=0)


def _stack_grasps(grasps: list[dict]) -> dict:
    """Per-image grasp dicts -> arrays over images ('score' None -> NaN)."""
    out = {}
    for k in grasps[0]:
        vals = [np.nan if g[k] is None else g[k] for g in grasps]
        out[k] = np.asarray(vals, np.int32 if k in ("u", "v") else np.float64)
    return out


# ------------------------------------------------------------------------------------------ the Predictor


class Predictor:
    """Maps and grasps of one model kind (see the module doc for the maps and `fsg_jax.data.decode` for the
    decoding rules).

    >>> p = Predictor.from_config({'name': 'fsgnet', 'fss_name': 'asgnet'}, variables, batch_size=4)
    >>> code = p.encode_support(supports_rgb, support_masks)           # once per target
    >>> out = p.predict(query_rgb, query_depth_mm, code, camera_k)     # any number of queries
    >>> out['grasp']['u'], out['grasp']['theta'], out['maps']['quality']

    `model`: an `FSGNet`, or {module: Linen module} of the kind's modules (`MODULES_OF_KIND`); `variables`
    ``{collection: {module: ...}}``. Images at the model's resolution: supports_rgb (K,H,W,3) 0..255,
    support_masks (K,H,W) {0,1}, seeds (K,max_sp,2) int32 or None (computed on the host: `seeds_for`);
    query_rgb (n,H,W,3) 0..255, query_depth_mm (n,H,W), camera_k (3,3) or (n,3,3) of the images given,
    valid_pixels (n,H,W) bool or None. Outputs are numpy, n rows: 'maps' of the kind, (n,H,W) each, and
    'grasp' {'u', 'v', 'x', 'y', 'theta', 'width_mm', 'width_px', 'jaw_px', 'depth_m', 'score'} (n,) and
    'point_m' (n,3) (`decode_grasp` per image; x, y = u, v, as the images are the view; widths converted
    from the Width head's unit, `Width.unit`, with the camera's fx and the grasp's depth). `border_px`:
    the excluded border of the argmax (None: upstream's rule scaled to the image, `upstream_border_px`).

    Frames: `grasp(rgb, depth_mm, support_rgb, support_masks, camk)` takes a whole frame, cuts the model
    view (`image_size`, `crop_size`) and maps the grasp back, as `fsg-jax predict`, the simulated trials and
    the evaluation do; `maps(batch)` is the evaluation's runner (a batch of episode items -> maps).
    `trace_counts` counts the traces of each program ('episode', 'encode_support', 'predict'; a shared
    `plain_program` counts in the Predictor that first built it).
    """

    def __init__(self, model, variables: Mapping[str, Any], batch_size: int = 1, *, kind: str = "fsgnet",
                 image_size: int | None = None, crop_size: int | None = None, max_sp: int | None = None,
                 uses_seeds: bool | None = None, seed_avg_sp_area: int = SEED_AVG_SP_AREA,
                 border_px: int | None = None, program: Callable = fast_program):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if kind not in MODULES_OF_KIND:
            raise ValueError(f"unknown model kind {kind!r}; known: {tuple(MODULES_OF_KIND)}")
        if isinstance(model, FSGNet):
            model = {m: getattr(model, m) for m in models_lib.FSGNET_MODULES if getattr(model, m) is not None}
        need = MODULES_OF_KIND[kind]
        held = {m for t in variables.values() for m in t}
        missing = [m for m in need if m not in model or m not in held]
        if missing:
            raise ValueError(f"model kind {kind!r} needs modules {list(need)}; missing {missing}")
        self.kind, self.batch_size = kind, int(batch_size)
        self.modules = {m: model[m] for m in need}
        self._variables = jax.device_put({c: {m: t[m] for m in need if m in t} for c, t in variables.items()})
        self.image_size = None if image_size is None else int(image_size)
        self.crop_size = crop_size
        fss_sp = getattr(self.modules["fss"], "max_sp", None)
        self.uses_seeds = fss_sp is not None if uses_seeds is None else bool(uses_seeds)
        self.max_sp = int(max_sp or fss_sp or 5)
        self.seed_avg_sp_area = int(seed_avg_sp_area)
        self.border_px = border_px
        self.trace_counts: collections.Counter = collections.Counter()
        configs = tuple((m, repr(self.modules[m])) for m in need)
        self._episode_fn = maps_fn(kind, self.modules)
        self._maps = program(self._counted("episode", self._episode_fn), self._variables, key=("maps", kind, configs))
        if kind in ("fsgnet", "backbone_fss"):
            self.model = FSGNet(**self.modules)
            self._encode = program(self._counted("encode_support", self._encode_fn), self._variables,
                                   key=("encode", kind, configs))
            self._predict = program(self._counted("predict", self._predict_fn), self._variables,
                                    key=("predict", kind, configs))

    @property
    def variables(self) -> dict:
        """The model variables on the device (the programs are bound to them; build a new Predictor for
        others)."""
        return self._variables

    @classmethod
    def from_config(cls, config: Mapping[str, Any], variables, batch_size: int = 1, **kwargs) -> "Predictor":
        """`config` = {'name': 'fsgnet', **`models.build` overrides} (a dict or ConfigDict)."""
        config = dict(config)
        name = config.pop("name", "fsgnet")
        if name != "fsgnet":
            raise ValueError(f"Predictor.from_config needs an 'fsgnet' model config, got name={name!r}")
        return cls(models_lib.build(name, **config), variables, batch_size, **kwargs)

    # ---- traced programs (Python side effects run once per trace) ----
    def _counted(self, name: str, fn: Callable) -> Callable:
        @functools.wraps(fn)  # the program's argument names are fn's
        def traced(*args, **kwargs):
            self.trace_counts[name] += 1
            return fn(*args, **kwargs)
        return traced

    def _encode_fn(self, variables, supports, masks, seeds):
        return self.model.apply(variables, normalize_rgb(supports), masks, seeds, train=False,
                                method=self.model.encode_support)

    def _predict_fn(self, variables, rgb, depth_mm, code):
        b = rgb.shape[0]
        code = jax.tree.map(lambda a: jnp.broadcast_to(a, (b,) + a.shape[1:]), code)
        out = self.model.apply(variables, normalize_rgb(rgb), normalize_depth(depth_mm)[..., None], code,
                               train=False, method=self.model.predict_with_support)
        return head_maps(self.kind, out, self.model.width.unit)

    # ---- host API ----
    def seeds_for(self, support_masks) -> np.ndarray:
        """Seeds of (..., H, W) support masks: (..., max_sp, 2) int32 (`support_seeds`)."""
        return support_seeds(support_masks, self.max_sp, self.uses_seeds, self.seed_avg_sp_area)

    def maps(self, batch: Mapping[str, np.ndarray]) -> dict:
        """The kind's maps (numpy) of a batch of episode items (query_rgb (B,H,W,3) 0..255, query_depth_mm
        (B,H,W), supports (B,K,H,W,3), support_masks (B,K,H,W), seeds (B,K,max_sp,2)), one program call."""
        b = {k: np.asarray(batch[k]) for k in BATCH_KEYS}
        for k in ("query_rgb", "supports", "support_masks"):
            b[k] = b[k].astype(np.float32)
        out = jax.tree.map(np.asarray, self._maps(b))
        return baseline_maps_of(out) if "fss_logits" in out else out

    def support_views(self, supports, masks, size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frame-sized supports and masks -> their model views of side `size` (default `image_size`;
        `fsg_jax.data.decode.support_views`)."""
        return support_views(supports, masks, int(size or self._need_image_size()))

    def view_size(self, shape: tuple[int, int], crop: int | None = None) -> int:
        """The model view's side for a frame of `shape`: `image_size`, or without one the crop's own side."""
        return self.image_size or int(crop or self.crop_size or min(shape[:2]))

    def grasp(self, rgb, depth_mm, support_rgb, support_masks, camk, crop: int | None = None) -> tuple[dict, dict]:
        """(grasp in frame pixels, view maps) of one frame: the centred model view (side `crop`, default
        `crop_size` or the frame's short side, resized to `view_size`), supports already at the view
        (`support_views`), seeds on the host, the episode program, and `decode_grasp` with the view's
        border."""
        depth_mm = np.asarray(depth_mm)
        size = self.view_size(depth_mm.shape, crop)
        view_rgb, view_depth, geom = query_view(rgb, depth_mm, size, crop or self.crop_size)
        support_masks = np.asarray(support_masks)
        batch = {"query_rgb": view_rgb[None], "query_depth_mm": view_depth[None],
                 "supports": np.asarray(support_rgb)[None], "support_masks": support_masks[None],
                 "seeds": self.seeds_for(support_masks)[None]}
        maps = {k: v[0] for k, v in self.maps(batch).items()}
        g = decode_grasp(maps, geom, depth_mm, np.asarray(camk), view_depth, self._border(size))
        return g, maps

    def encode_support(self, supports_rgb, support_masks, seeds=None):
        """Support code of one target from (K,H,W,3) RGB 0..255, (K,H,W) masks and (K,max_sp,2) seeds."""
        supports = np.asarray(supports_rgb, np.float32)
        if supports.ndim != 4 or supports.shape[-1] != 3:
            raise ValueError(f"supports_rgb must be (K, H, W, 3), got {supports.shape}")
        masks = np.asarray(support_masks, np.float32)
        if masks.shape != supports.shape[:3]:
            raise ValueError(f"support_masks must be (K, H, W) = {supports.shape[:3]}, got {masks.shape}")
        seeds = self.seeds_for(masks) if seeds is None else np.asarray(seeds, np.int32)
        return self._encode(supports[None], masks[None], seeds[None])

    def predict(self, query_rgb, query_depth_mm, support_code, camera_k, valid_pixels=None) -> dict:
        """Maps and grasps of queries, reusing a support code (see the class doc)."""
        program = lambda rgb, depth_mm: self._predict(rgb, depth_mm, support_code)  # noqa: E731
        return self._batched(program, query_rgb, query_depth_mm, camera_k, valid_pixels, {})

    def predict_episodes(self, query_rgb, query_depth_mm, supports_rgb, support_masks, seeds, camera_k,
                         valid_pixels=None) -> dict:
        """Full episodes: per-query supports (n,K,H,W,3) 0..255, masks (n,K,H,W), seeds (n,K,max_sp,2) or
        None (`seeds_for`)."""
        masks = np.asarray(support_masks, np.float32)
        seeds = self.seeds_for(masks) if seeds is None else np.asarray(seeds, np.int32)
        per_row = {"supports": np.asarray(supports_rgb, np.float32), "support_masks": masks, "seeds": seeds}
        program = lambda rgb, depth_mm, **rest: self._maps(  # noqa: E731
            {"query_rgb": rgb, "query_depth_mm": depth_mm, **rest})
        return self._batched(program, query_rgb, query_depth_mm, camera_k, valid_pixels, per_row)

    def _need_image_size(self) -> int:
        if self.image_size is None:
            raise ValueError("this Predictor has no image_size (the model view's side): pass image_size=")
        return self.image_size

    def _border(self, size: int) -> int:
        return upstream_border_px(size) if self.border_px is None else int(self.border_px)

    def _batched(self, program, query_rgb, query_depth_mm, camera_k, valid_pixels, per_row: dict) -> dict:
        rgb = np.asarray(query_rgb, np.float32)
        depth = np.asarray(query_depth_mm, np.float32)
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:3]:
            raise ValueError(f"query_rgb must be (n,H,W,3) and query_depth_mm (n,H,W); got {rgb.shape}, "
                             f"{depth.shape}")
        n, h, w = depth.shape
        k = np.asarray(camera_k, np.float64)
        k = np.broadcast_to(k, (n, 3, 3)) if k.shape == (3, 3) else k
        if k.shape != (n, 3, 3):
            raise ValueError(f"camera_k must be (3,3) or (n,3,3), got {np.shape(camera_k)}")
        vp = None if valid_pixels is None else np.asarray(valid_pixels, bool)
        rows = {"rgb": rgb, "depth_mm": depth, **per_row}
        results = []
        for start in range(0, n, self.batch_size):
            m = min(self.batch_size, n - start)
            batch = {name: _pad_rows(x[start:start + m], self.batch_size) for name, x in rows.items()}
            results.append(jax.tree.map(lambda x: np.asarray(x)[:m], program(**batch)))
        maps = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *results)
        if "fss_logits" in maps:
            maps = baseline_maps_of(maps)
        view = ViewGeometry(0, 0, w, w)  # the images are the view: x, y = u, v
        border = self._border(min(h, w))
        grasps = [decode_grasp({key: x[i] for key, x in maps.items()}, view, depth[i], k[i], depth[i], border,
                               None if vp is None else vp[i]) for i in range(n)]
        return {"maps": maps, "grasp": _stack_grasps(grasps)}
