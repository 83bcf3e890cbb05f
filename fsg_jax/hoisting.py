"""`hoisted_jit`: a `jax.jit` whose work on the first argument alone (the variables) runs once, not per call.

Inference calls one program many times with the same variables. Part of that program depends on the
variables only: eval-mode BatchNorm's ``scale * rsqrt(var + eps)`` (109 of them in FSG-Net with ASGNet),
the Winograd kernel transforms (`models/winograd.py`), reshaped and padded kernels. XLA recomputes all of it
on every call, as small separate kernels. `hoisted_jit(fn)` instead

1. traces ``fn(variables, *args, **kwargs)`` once per input signature and inlines the calls in its jaxpr
   (``jit``, ``custom_vjp`` / ``custom_jvp``: the program is only evaluated, never differentiated);
2. marks each equation whose inputs are all known from the variables (or constants) as *hoisted*, unless
   it has effects, has no variable input at all (iota, constants: XLA folds those itself), or its output
   is more than `MAX_GROWTH` times the size of its inputs (broadcasts of a bias to an image: cheaper to
   recompute inside a fusion than to store and read), or it is a view (reshape, rank broadcast) that only
   per-call equations read (XLA makes those free; hoisting them would store a copy of the variable);
3. compiles one program that computes the hoisted values the rest needs (the residuals) from the
   variables, and one that computes the outputs from the residuals and the other arguments.

The residuals are computed on the first call with a given variables object and kept with it (a call with
other variables, even of the same shapes, computes them again). Residuals of rank <= 1 and at most
`PACK_MAX` elements (BatchNorm scales and shifts, biases: 528 of the 708 in FSG-Net's cached query) are
passed packed into one array per dtype, which the per-call program slices (the slices fuse into their
consumers): each argument of a call costs its dispatch time. The other residuals that are variables
unchanged are the caller's arrays, not copies. `HoistedJit.bind(variables)` fixes the variables, so that a
call does not flatten and compare them again (~0.4 ms for FSG-Net's 637 arrays). The outputs equal `jax.jit(fn)`'s to float rounding: the same operations
run, in two programs instead of one (XLA may fuse, and so round, differently across the split).
Python side effects of `fn` (counters) run once per trace, as under `jax.jit`. It is for evaluation: the
inlined custom derivatives are gone, so do not differentiate through it (train steps use `jax.jit`).

Measured (FSG-Net with ASGNet, 65 px cached-support query, 2 cores, 100 interleaved calls each): 34.5 ->
33.4 ms per call (best), 35.3 -> 34.2 ms (median), bit-identical outputs. Packing and binding then cut the
call's dispatch (the time before the program starts) from 2.8 to 1.1 ms: 182 inputs instead of 708.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
from jax.extend import core as jcore
from jax._src import core as _core
from jax._src import source_info_util

# Equations whose output has more than this many times the elements of their inputs stay in the per-call
# program (a (C,) bias broadcast to (B, H, W, C), an iota). The Winograd kernel transform, (36, 9) x
# (9, Cin * Cout), grows 4x and is hoisted.
MAX_GROWTH = 4

# Residuals of at most this many elements and rank <= 1 are passed packed (one array per dtype).
PACK_MAX = 4096

_VIEWS = {"reshape", "squeeze", "expand_dims", "broadcast_in_dim"}

# Call-like primitives whose body is evaluated in place of the call (their `params` key holding it).
_INLINED = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
            "custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr",
            "custom_vjp_call_jaxpr": "fun_jaxpr", "remat": "jaxpr", "checkpoint": "jaxpr"}


def _read(env, v):
    return v.val if isinstance(v, jcore.Literal) else env[v]


def _bind(eqn, invals):
    params = eqn.primitive.get_bind_params(eqn.params)
    name_stack = source_info_util.current_name_stack() + eqn.source_info.name_stack
    with source_info_util.user_context(eqn.source_info.traceback, name_stack=name_stack), eqn.ctx.manager:
        out = eqn.primitive.bind(*invals, **params)
    return out if eqn.primitive.multiple_results else [out]


def _eval_inlined(jaxpr, consts, *args):
    """`core.eval_jaxpr`, with the bodies of call-like equations evaluated in place (recursively)."""
    env = dict(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        invals = [_read(env, v) for v in eqn.invars]
        key = _INLINED.get(eqn.primitive.name)
        inner = eqn.params.get(key) if key else None
        if isinstance(inner, _core.ClosedJaxpr):
            outs = _eval_inlined(inner.jaxpr, inner.consts, *invals)
        elif isinstance(inner, _core.Jaxpr) and not inner.constvars:
            outs = _eval_inlined(inner, (), *invals)
        else:
            outs = _bind(eqn, invals)
        env.update(zip(eqn.outvars, outs))
    return [_read(env, v) for v in jaxpr.outvars]


def _eval_eqns(jaxpr, consts, bindings, hoisted, which: bool) -> dict:
    """The environment after evaluating the equations of flat `jaxpr` whose hoisted flag is `which`, from
    its constants and the given (var, value) `bindings`."""
    env = dict(zip(jaxpr.constvars, consts))
    env.update(bindings)
    for eqn, h in zip(jaxpr.eqns, hoisted):
        if h == which:
            env.update(zip(eqn.outvars, _bind(eqn, [_read(env, v) for v in eqn.invars])))
    return env


def _size(v) -> int:
    return math.prod(getattr(v.aval, "shape", ()))


def plan(jaxpr, known_invars, max_growth: int = MAX_GROWTH) -> tuple[list[bool], list]:
    """(hoisted flag of each equation, residuals: the hoisted or known variables the rest of `jaxpr`
    reads, or that are outputs). `known_invars` flags `jaxpr.invars`; its constvars count as known."""
    known = set(jaxpr.constvars) | {v for v, k in zip(jaxpr.invars, known_invars) if k}
    hoisted = []
    for eqn in jaxpr.eqns:
        ins = [v for v in eqn.invars if not isinstance(v, jcore.Literal)]
        ok = (not eqn.effects and ins and all(v in known for v in ins)
              and sum(_size(v) for v in eqn.outvars) <= max_growth * sum(_size(v) for v in ins))
        hoisted.append(bool(ok))
        if ok:
            known.update(eqn.outvars)
    # Views (reshapes, rank broadcasts) that only per-call equations read stay there (XLA makes them free
    # bitcasts or fuses them), so the residual is the variable itself rather than a copy of it.
    read_by_hoisted: set = set()
    for i in reversed(range(len(jaxpr.eqns))):
        eqn = jaxpr.eqns[i]
        if hoisted[i] and eqn.primitive.name in _VIEWS and not read_by_hoisted & set(eqn.outvars):
            hoisted[i] = False
            known.difference_update(eqn.outvars)
        if hoisted[i]:
            read_by_hoisted.update(v for v in eqn.invars if not isinstance(v, jcore.Literal))
    needed = []
    for eqn, h in zip(jaxpr.eqns, hoisted):
        if not h:
            needed += [v for v in eqn.invars if not isinstance(v, jcore.Literal) and v in known]
    needed += [v for v in jaxpr.outvars if not isinstance(v, jcore.Literal) and v in known]
    return hoisted, list(dict.fromkeys(needed))


class _Program:
    """One input signature's split program."""

    def __init__(self, fn, variables, args, kwargs, compiler_options, max_growth, pack_max):
        var_leaves, self.var_tree = jax.tree.flatten(variables)
        arg_leaves, self.arg_tree = jax.tree.flatten((args, kwargs))
        n_var = len(var_leaves)
        out_tree = []

        def flat(*leaves):
            v = jax.tree.unflatten(self.var_tree, leaves[:n_var])
            a, k = jax.tree.unflatten(self.arg_tree, leaves[n_var:])
            out, tree = jax.tree.flatten(fn(v, *a, **k))
            out_tree.append(tree)
            return out

        traced = jax.make_jaxpr(flat)(*var_leaves, *arg_leaves)
        self.out_tree = out_tree[0]
        flat_closed = jax.make_jaxpr(lambda *xs: _eval_inlined(traced.jaxpr, traced.consts, *xs))(
            *var_leaves, *arg_leaves)
        jaxpr, consts = flat_closed.jaxpr, flat_closed.consts
        self.jaxpr = jaxpr
        self.hoisted, residuals = plan(jaxpr, [True] * n_var + [False] * len(arg_leaves), max_growth)
        invar_pos = {v: i for i, v in enumerate(jaxpr.invars[:n_var])}
        # small vector residuals (BatchNorm scales and shifts, biases) travel packed, one array per dtype:
        # each argument of a call costs its dispatch ~1-2 us, and their slices fuse into the consumers
        by_dtype: dict = {}
        for v in residuals:
            if len(v.aval.shape) <= 1 and _size(v) <= pack_max:
                by_dtype.setdefault(v.aval.dtype, []).append(v)
        packs = list(by_dtype.values())  # the residuals in each packed array, in order
        packed = {v for vs in packs for v in vs}
        separate = [v for v in residuals if v not in packed]
        # separate residuals that are variables are passed through; the rest are computed by `prepare`
        self.res_from_var = [invar_pos.get(v) for v in separate]
        computed = [v for v, i in zip(separate, self.res_from_var) if i is None]

        def prepare(var_leaves):
            env = _eval_eqns(jaxpr, consts, zip(jaxpr.invars[:n_var], var_leaves), self.hoisted, True)
            return ([env[v] for v in computed],
                    [jax.numpy.concatenate([jax.numpy.ravel(_read(env, v)) for v in vs]) for vs in packs])

        def run(res_values, arg_leaves):
            sep_values, pack_values = res_values
            bindings = [*zip(separate, sep_values), *zip(jaxpr.invars[n_var:], arg_leaves)]
            for vs, pack in zip(packs, pack_values):
                offset = 0
                for v in vs:
                    n = _size(v)
                    bindings.append((v, jax.lax.slice(pack, (offset,), (offset + n,)).reshape(v.aval.shape)))
                    offset += n
            env = _eval_eqns(jaxpr, consts, bindings, self.hoisted, False)
            return [_read(env, v) for v in jaxpr.outvars]

        self._prepare = jax.jit(prepare, compiler_options=compiler_options or None)
        self._run = jax.jit(run, compiler_options=compiler_options or None)
        self._cached: tuple[int, Any] | None = None
        self._compiled: jax.stages.Compiled | None = None

    @property
    def num_hoisted(self) -> int:
        return sum(self.hoisted)

    def residual_values(self, var_leaves, version: int) -> tuple[list, list]:
        """The per-call program's residuals for these variables, (separate ones, packed arrays), kept
        while `version` is the same."""
        if self._cached is None or self._cached[0] != version:
            computed, packs = self._prepare(var_leaves)
            computed = iter(computed)
            self._cached = (version, ([var_leaves[i] if i is not None else next(computed)
                                       for i in self.res_from_var], packs))
        return self._cached[1]

    def compiled(self, var_leaves, version: int, arg_leaves) -> jax.stages.Compiled:
        """The per-call program's executable (compiled on first use; one per program)."""
        if self._compiled is None:
            self._compiled = self._run.lower(self.residual_values(var_leaves, version), arg_leaves).compile()
        return self._compiled

    def __call__(self, var_leaves, version: int, arg_leaves):
        run = self.compiled(var_leaves, version, arg_leaves)
        return jax.tree.unflatten(self.out_tree, run(self.residual_values(var_leaves, version), arg_leaves))


def _signature(leaves, tree):
    """The jit cache key of flattened inputs: tree structure, shapes, dtypes, weak types (Python scalars by
    type, as jit treats them)."""
    return tree, tuple((tuple(x.shape), x.dtype, getattr(x, "weak_type", False)) if hasattr(x, "dtype")
                       else type(x) for x in leaves)


class HoistedJit:
    """``hoisted_jit(fn)(variables, *args, **kwargs)`` == ``jax.jit(fn)(variables, *args, **kwargs)``, with
    the work on `variables` alone done once per variables object (see the module docstring). One split
    program per input signature (tree structure, shapes, dtypes); `programs` holds them."""

    def __init__(self, fn: Callable, compiler_options: dict | None = None, max_growth: int = MAX_GROWTH,
                 pack_max: int = PACK_MAX):
        self.fn, self.compiler_options, self.max_growth, self.pack_max = fn, compiler_options, max_growth, pack_max
        self.programs: dict[Any, _Program] = {}
        self._variables: tuple[list, int, int] | None = None  # (leaves, signature token, version) of the last ones
        self._tokens: dict[Any, int] = {}
        self._version = -1

    def _variables_key(self, var_leaves, var_tree) -> tuple[int, int]:
        """(signature token, version) of these variables: the last ones' if every leaf is the same array."""
        last = self._variables
        if last is not None and len(last[0]) == len(var_leaves) and all(
                a is b for a, b in zip(last[0], var_leaves)):
            return last[1], last[2]
        self._version += 1
        # the signature as a small token, so that each call's program lookup hashes no long tuple
        token = self._tokens.setdefault(_signature(var_leaves, var_tree), len(self._tokens))
        self._variables = (var_leaves, token, self._version)
        return token, self._version

    def _cache_size(self) -> int:
        """Compiled per-call programs (as `jax.jit(...)._cache_size()`)."""
        return sum(p._compiled is not None for p in self.programs.values())

    def _lookup(self, token, var_leaves, var_tree, args, kwargs):
        arg_leaves, arg_tree = jax.tree.flatten((args, kwargs))
        key = (token, _signature(arg_leaves, arg_tree))
        program = self.programs.get(key)
        if program is None:
            variables = jax.tree.unflatten(var_tree, var_leaves)
            program = self.programs[key] = _Program(self.fn, variables, args, kwargs, self.compiler_options,
                                                    self.max_growth, self.pack_max)
        return program, arg_leaves

    def _program(self, variables, args, kwargs):
        var_leaves, var_tree = jax.tree.flatten(variables)
        token, version = self._variables_key(var_leaves, var_tree)
        program, arg_leaves = self._lookup(token, var_leaves, var_tree, args, kwargs)
        return program, var_leaves, version, arg_leaves

    def __call__(self, variables, *args, **kwargs):
        program, var_leaves, version, arg_leaves = self._program(variables, args, kwargs)
        return program(var_leaves, version, arg_leaves)

    def compiled(self, variables, *args, **kwargs) -> jax.stages.Compiled:
        """The per-call program's executable for these inputs, the one calls use (``.memory_analysis()``,
        ``.as_text()``); its inputs are ((separate residuals, packed small residuals), flattened args).
        Compiles and computes the residuals if needed."""
        program, var_leaves, version, arg_leaves = self._program(variables, args, kwargs)
        return program.compiled(var_leaves, version, arg_leaves)

    def bind(self, variables) -> "BoundHoistedJit":
        """``f(*args, **kwargs) == self(variables, *args, **kwargs)`` for these variables as they are now.

        The variables are flattened once, here, rather than on every call (for FSG-Net's 637 arrays the
        flattening and the identity check cost ~0.4 ms per call). Later changes to the containers in
        `variables` (a dict entry replaced) are not seen; bind the new variables instead."""
        var_leaves, var_tree = jax.tree.flatten(variables)
        token, version = self._variables_key(var_leaves, var_tree)
        return BoundHoistedJit(self, var_leaves, var_tree, token, version)


class BoundHoistedJit:
    """`HoistedJit.bind`'s result: the hoisted program with its variables fixed."""

    def __init__(self, hoisted: HoistedJit, var_leaves, var_tree, token: int, version: int):
        self.hoisted, self._var_leaves, self._var_tree = hoisted, var_leaves, var_tree
        self._token, self._version = token, version

    def _program(self, args, kwargs):
        return self.hoisted._lookup(self._token, self._var_leaves, self._var_tree, args, kwargs)

    def __call__(self, *args, **kwargs):
        program, arg_leaves = self._program(args, kwargs)
        return program(self._var_leaves, self._version, arg_leaves)

    def _cache_size(self) -> int:
        return self.hoisted._cache_size()

    def compiled(self, *args, **kwargs) -> jax.stages.Compiled:
        """As `HoistedJit.compiled` for the bound variables."""
        program, arg_leaves = self._program(args, kwargs)
        return program.compiled(self._var_leaves, self._version, arg_leaves)


def hoisted_jit(fn: Callable, compiler_options: dict | None = None, max_growth: int = MAX_GROWTH,
                pack_max: int = PACK_MAX) -> HoistedJit:
    """`jax.jit` for ``fn(variables, *args, **kwargs)`` that computes its variables-only work once."""
    return HoistedJit(fn, compiler_options, max_growth, pack_max)
