"""An entry point called inside an eager `jax.vmap`, run as one cached `jit(vmap)` program.

Inside an eager `jax.vmap` (no `jit` around it) the batch trace is JAX's current trace, so even
a jitted function called with concrete arrays takes JAX's Python path: its program is batched
equation by equation and dispatched again on every call, at a cost that grows with its
arguments and outputs (a `Params` has 77 leaves, a `Trajectory` 27). Here such a call is
recognised at the door (its tracers are the batch tracers of one eager `vmap`, holding concrete
arrays) and the arrays inside them are handed to one `jax.jit(jax.vmap(fun))`, compiled once per
structure, which JAX dispatches on its C++ path; the results are handed back to the `vmap` as
its batch tracers. Anything else (`jit`, `grad`, nested `vmap`, a `vmap` inside `grad`) is left to
JAX's own transformations: `call` returns `None`.

This reads JAX's batch tracers (`jax._src.interpreters.batching`, jax 0.10): if a future JAX
changes them so that a call is not recognised, `call` returns `None` and the entry point runs
as before, only slower (tests/test_params.py checks that the path is taken, and
tests/test_transforms.py where it is not).

The same cache serves an eager call with concrete arguments (`concrete_call`): one `jax.jit`
over the flat array leaves, without `eqx.filter_jit`'s partition of the arguments and outputs
on every call.
"""

import logging

import equinox as eqx
import jax
import numpy as np
from jax._src import core
from jax._src.array import ArrayImpl
from jax._src.interpreters import batching

# `jit(vmap(fun))` by the call's structure: the pytree, which leaves are arrays and their batch
# axes, the static leaves and arguments.
_PROGRAMS: dict = {}
# The batch tracer's type for a batched output's type: JAX computes it from the array on every
# tracer it makes (the cost of about 27 outputs); it depends on that type alone.
_UNBATCHED_AVALS: dict = {}
# How many calls took the path (for the test that checks it is taken).
calls = 0
_NOT_THIS_PATH = object()  # a structure whose program closes over the batch's tracers


# At most this many programs are kept (the oldest go first): a caller passing a new static
# leaf on every call (a fresh lambda as the road-feel law) compiles on every call, as under
# `eqx.filter_jit`, and must not also grow this cache without bound.
_MAX_PROGRAMS = 256


def _remember(key, program):
    if len(_PROGRAMS) >= _MAX_PROGRAMS:
        del _PROGRAMS[next(iter(_PROGRAMS))]
    _PROGRAMS[key] = program
    return program


def _closes_over_tracers(function) -> bool:
    """Whether a function holds a tracer in its closure (`lambda x: s * x` inside the vmap)."""
    for cell in getattr(function, "__closure__", None) or ():
        try:
            contents = cell.cell_contents
        except ValueError:  # an empty cell
            continue
        if any(isinstance(x, core.Tracer) for x in jax.tree.leaves(contents)):
            return True
    return False


def _batch_trace(leaves):
    """The batch trace of one eager `vmap` if every tracer among `leaves` is its batch tracer,
    holding a concrete array, and it is the current trace; else `None`."""
    trace = None
    for x in leaves:
        if isinstance(x, core.Tracer):
            if type(x) is not batching.BatchTracer or isinstance(x.val, core.Tracer):
                return None
            if trace is None:
                trace = x._trace
            elif x._trace is not trace:
                return None
    return _eager(trace)


def _eager(trace):
    """`trace` if it is the batch trace of one eager `vmap` (its parent evaluates, no named
    axis) and the current trace; else `None`."""
    if (trace is None or type(trace.parent_trace) is not core.EvalTrace or core.trace_ctx.trace is not trace
            or trace.axis_data.name is not core.no_axis_name  # a named axis: collectives may use it
            or trace.axis_data.spmd_name is not None or getattr(trace.axis_data, "_ema", None) is not None):
        return None
    return trace


class _Program:
    """One compiled `jit(vmap(fun))` over the flat array leaves of a call (`jit(fun)` where
    `batched` is false)."""

    def __init__(self, fun, treedef, kinds, static_leaves, static_args, batched=True):
        in_axes = [kind for kind in kinds if kind != "static"]
        self.out_tree = None

        def flat(*arrays):
            arrays, statics = iter(arrays), iter(static_leaves)
            leaves = [next(statics) if kind == "static" else next(arrays) for kind in kinds]
            out = fun(*jax.tree.unflatten(treedef, leaves), *static_args)
            if not batched:  # the pytree itself: JAX builds it from the outputs faster
                return out
            leaves, self.out_tree = jax.tree.flatten(out)
            return leaves

        self.jitted = jax.jit(jax.vmap(flat, in_axes=in_axes) if batched else flat)


def call(fun, args: tuple, static_args: tuple = ()):
    """`fun(*args, *static_args)` as one batched program when the call is made inside an eager
    `jax.vmap` only (see the module's docstring); `None` when it is not, for the caller to run
    `fun` as it would elsewhere. `args` are pytrees (their array leaves cross the program's
    boundary, the others are static like `static_args`, which must be hashable)."""
    global calls
    leaves, treedef = jax.tree.flatten(args)
    # `_batch_trace` and the arguments of the program in one pass over the leaves: every tracer
    # must be a batch tracer of one trace holding a concrete array (else JAX's own
    # transformations run: `None`).
    kinds, arrays, statics, trace = [], [], [], None
    try:
        for x in leaves:
            kind = type(x)
            if kind in _CONCRETE_ARRAYS:  # most leaves: the unbatched parameters
                kinds.append(None)
                arrays.append(x)
            elif kind is batching.BatchTracer:
                if trace is None:
                    trace = x._trace
                elif x._trace is not trace:
                    return None
                val = x.val
                if isinstance(val, core.Tracer):
                    return None
                kinds.append(x.batch_dim)  # an int, or None for an unbatched value
                arrays.append(val)
            elif isinstance(x, core.Tracer):
                return None
            elif isinstance(x, (jax.Array, np.ndarray)):
                kinds.append(None)
                arrays.append(x)
            elif callable(x) and _closes_over_tracers(x):  # a law closed over the batch: JAX's own batching
                return None
            else:
                kinds.append("static")
                statics.append(x)
    except AttributeError:  # a JAX whose tracers are built otherwise: its own batching runs
        return None
    try:
        trace = _eager(trace)
    except AttributeError:  # a JAX whose traces are built otherwise: its own batching runs
        trace = None
    if trace is None:
        return None
    key = (fun, treedef, tuple(kinds), tuple(statics), static_args)
    try:
        program = _PROGRAMS.get(key)
    except TypeError:  # an unhashable static leaf: not this path
        return None
    if program is _NOT_THIS_PATH:
        return None
    if program is None:
        program = _remember(key, _Program(fun, treedef, kinds, tuple(statics), static_args))
    _CALLBACK_LOGGER.addFilter(_quiet_check_failures)
    try:
        with core.set_current_trace(trace.parent_trace):
            outs = program.jitted(*arrays)
            # A check inside the program fails when it runs: wait for it, so that its error is
            # raised here, as `eqx.filter_jit` raises it.
            if outs:
                outs[0].block_until_ready()
    except jax.errors.UnexpectedTracerError:
        # A tracer of the batch reached the program some other way (a function nested in a
        # closure, say): the program cannot be built apart from the vmap; JAX batches the call.
        _PROGRAMS[key] = _NOT_THIS_PATH
        return None
    except jax.errors.JaxRuntimeError as e:
        message = _equinox_message(str(e))
        if message is None:
            raise
        raise eqx.EquinoxRuntimeError(message) from None
    finally:
        _CALLBACK_LOGGER.removeFilter(_quiet_check_failures)
    calls += 1
    return jax.tree.unflatten(program.out_tree, [_batched(trace, x) for x in outs])


def concrete_call(fun, args: tuple, static_args: tuple = ()):
    """`fun(*args, *static_args)` as one cached `jax.jit` program over the array leaves of
    `args` when none of them is traced; `None` when one is (for the caller to run `fun` as it
    would under a transformation). What `eqx.filter_jit` does for concrete arguments, at less
    cost a call: equinox partitions the arguments and the outputs in Python on every call
    (about 0.2 ms of a 0.5-ms simulation of 0.01 s, docs/engine.md). Dispatched
    asynchronously, as a jitted call is: for a `fun` without runtime checks (`simulate`'s
    concrete calls check their values at the door, none in the program)."""
    leaves, treedef = jax.tree.flatten(args)
    kinds, arrays, statics = [], [], []
    for x in leaves:
        if type(x) in _CONCRETE_ARRAYS:  # the common case, before the slower instance checks
            kinds.append(None)
            arrays.append(x)
        elif isinstance(x, core.Tracer):
            return None
        elif isinstance(x, (jax.Array, np.ndarray)):
            kinds.append(None)
            arrays.append(x)
        else:
            kinds.append("static")
            statics.append(x)
    key = (fun, treedef, tuple(kinds), tuple(statics), static_args, False)
    try:
        program = _PROGRAMS.get(key)
    except TypeError:  # an unhashable static leaf: `eqx.filter_jit` says what it needs
        return None
    if program is None:
        program = _remember(key, _Program(fun, treedef, kinds, tuple(statics), static_args, batched=False))
    return program.jitted(*arrays)


_CONCRETE_ARRAYS = frozenset({ArrayImpl, np.ndarray})
_CALLBACK_LOGGER = logging.getLogger("jax._src.callback")
_EQUINOX_PREFIX = "_EquinoxRuntimeError: "


def _quiet_check_failures(record: logging.LogRecord) -> bool:
    """Leave out JAX's log line for a failed check (the error itself is raised), as
    `eqx.filter_jit` does."""
    return record.getMessage() != "jax.pure_callback failed"


def _equinox_message(text: str) -> str | None:
    """The message of an `eqx.error_if` that failed inside a program run by plain `jax.jit`
    (JAX wraps it in a long runtime error), or `None`."""
    start = text.find(_EQUINOX_PREFIX)
    if start < 0:
        return None
    message = text[start + len(_EQUINOX_PREFIX):]
    return message.split("\n\n\n--------------------")[0].strip()


def _batched(trace, x):
    """`x` (batched along its first axis) as a batch tracer of `trace`."""
    aval = x.aval
    unbatched = _UNBATCHED_AVALS.get(aval)
    if unbatched is None:
        tracer = batching.BatchTracer(trace, x, 0)
        _UNBATCHED_AVALS[aval] = tracer.aval
        return tracer
    # What `BatchTracer.__init__` sets, with the type it would compute (which costs more than
    # the rest of the call's own work).
    tracer = object.__new__(batching.BatchTracer)
    tracer._trace, tracer.aval, tracer.val, tracer.batch_dim, tracer.source_info = trace, unbatched, x, 0, None
    return tracer
