"""Second-order forward-mode jets of scalars in compiled code (numba).

:mod:`torchdrift.dynamics.jets` differentiates the model code written against ``xp`` with
array jets, one NumPy or torch call per operation. Here a jet is one point's value with its
gradient and Hessian over ``n`` seed variables, a named tuple of floats (no allocation), and
numba compiles the same model code with ``xp = math``: the arithmetic operators, ``abs``
and ``math.sin, cos, atan, sqrt, exp, log`` are overloaded for jets, so a jitable model
function called with jets returns jets. Three families: :data:`NOMINAL` (``n = 5``: the
nominal model's ``[V, beta, r, delta, F_xr]``, also any other five seeds, e.g. the
path-error step's ``[speed, turn, e, chi, s]``) and :data:`PATH` (``n = 9``: the path-error
step's ``[mu; mu+; e, chi, s]``), and the first-order twin :data:`NOMINAL_FIRST` (no
Hessians, the same gradients to the bit); :func:`seeds_like` makes seeds of another jet's
family. A Hessian keeps its upper triangle, row by row (``Family.upper_i``,
``Family.upper_j``).

The elementwise tuple expressions are generated once at import (numba has no tuple
comprehensions); every overload inlines, so a model evaluation is straight-line code.
"""

from __future__ import annotations

import math
import operator
from collections import namedtuple
from typing import NamedTuple

import numpy as np

try:
    import numba
    from numba import types
    from numba.extending import overload
except ImportError:                                   # pragma: no cover - numba is a dependency
    numba = None


class Family(NamedTuple):
    """The jets of ``n`` seeds: their class (fields ``v``, ``g [n]``, ``h``), the Hessian
    layout, ``seeds(z0, ..., z_{n-1})`` (the ``n`` input jets), ``chain(a, v, d1, d2)``
    (``f(a)`` from ``f``'s value and derivatives at ``a.v``) and ``helpers``: the compiled
    helpers by name (``Jet, seeds, seeds_of`` (of a tuple), ``add, mul, scale, shift, chain,
    reciprocal``), the namespace the operators' implementations are written in."""

    n: int
    jet: type
    upper_i: np.ndarray
    upper_j: np.ndarray
    seeds: object
    chain: object
    helpers: dict


def _family(n: int, name: str, second_order: bool = True) -> Family:
    """Generate the jet class of ``n`` seeds and its compiled helpers (without
    ``second_order`` a jet's ``h`` is the empty tuple: its gradients alone, the same
    arithmetic, a third to a fifth of the work)."""
    upper = [(i, j) for i in range(n) for j in range(i, n)] if second_order else []
    helpers = {"Jet": namedtuple(name, "v g h")}

    def grad(fmt: str) -> str:
        return _tuple(fmt.format(i=i) for i in range(n))

    def hess(fmt: str) -> str:
        return _tuple(fmt.format(k=k, i=i, j=j) for k, (i, j) in enumerate(upper))

    def helper(fname: str, args: str, body: str) -> None:
        helpers[fname] = numba.njit(inline="always")(_function(fname, args, body, helpers))

    unit = lambda i: _tuple("1.0" if j == i else "0.0" for j in range(n))  # noqa: E731
    zeros = _tuple(["0.0"] * len(upper))
    helper("seeds", ", ".join(f"z{i}" for i in range(n)),
           _tuple(f"Jet(z{i}, {unit(i)}, {zeros})" for i in range(n)))
    helper("seeds_of", "values", "seeds(" + ", ".join(f"values[{i}]" for i in range(n)) + ")")
    helper("add", "a, b", f"Jet(a.v + b.v, {grad('a.g[{i}] + b.g[{i}]')}, "
           f"{hess('a.h[{k}] + b.h[{k}]')})")
    helper("mul", "a, b", f"Jet(a.v * b.v, {grad('a.v * b.g[{i}] + b.v * a.g[{i}]')}, "
           + hess("a.v * b.h[{k}] + b.v * a.h[{k}] + a.g[{i}] * b.g[{j}] + b.g[{i}] * a.g[{j}]")
           + ")")
    helper("scale", "a, c", f"Jet(a.v * c, {grad('a.g[{i}] * c')}, {hess('a.h[{k}] * c')})")
    helper("shift", "a, c", "Jet(a.v + c, a.g, a.h)")
    helper("chain", "a, v, d1, d2", f"Jet(v, {grad('d1 * a.g[{i}]')}, "
           f"{hess('d1 * a.h[{k}] + d2 * a.g[{i}] * a.g[{j}]')})")
    inv = "(1.0 / a.v)"
    helper("reciprocal", "a", f"chain(a, {inv}, -{inv} * {inv}, 2.0 * {inv} * {inv} * {inv})")
    return Family(n, helpers["Jet"], np.array([i for i, _ in upper], dtype=np.int64),
                  np.array([j for _, j in upper], dtype=np.int64), helpers["seeds"],
                  helpers["chain"], helpers)


def _tuple(items) -> str:
    """Python source of the tuple of the source strings ``items``."""
    items = list(items)
    return "(" + ", ".join(items) + ",)" if items else "()"


def _function(name: str, args: str, body: str, namespace: dict):
    """The Python function ``name(args) = body`` with ``namespace`` as its globals."""
    exec(f"def {name}({args}):\n    return {body}\n", namespace)
    return namespace.pop(name)


def seeds_like(a, values):
    """The seed jets of the tuple ``values`` in the family of the jet ``a`` (its order:
    second-order seeds for a second-order jet; compiled code only)."""
    raise NotImplementedError("scalar_jets.seeds_like runs in numba-compiled code only")


def chain(a, v, d1, d2):
    """``f(a)`` of a jet ``a`` from ``f``'s value ``v`` and first and second derivatives
    ``d1``, ``d2`` at ``a.v`` (compiled code only: e.g. a table lookup's slope)."""
    raise NotImplementedError("scalar_jets.chain runs in numba-compiled code only")


if numba is not None:
    NOMINAL = _family(5, "ScalarJet")
    PATH = _family(9, "ScalarJet9")
    NOMINAL_FIRST = _family(5, "ScalarJet5First", second_order=False)
    _FAMILIES = {f.jet: f for f in (NOMINAL, PATH, NOMINAL_FIRST)}

    def _of(t) -> Family | None:
        """The family of a numba type (``None``: not a jet)."""
        return _FAMILIES.get(t.instance_class) if isinstance(t, types.BaseNamedTuple) else None

    def _number(t) -> bool:
        return isinstance(t, (types.Float, types.Integer))

    # each operator on (jet, jet) of one family, (jet, number) and (number, jet), written
    # with the family's helpers
    _BINARY = {
        operator.add: ("add(a, b)", "shift(a, b)", "shift(b, a)"),
        operator.sub: ("add(a, scale(b, -1.0))", "shift(a, -b)", "shift(scale(b, -1.0), a)"),
        operator.mul: ("mul(a, b)", "scale(a, b)", "scale(b, a)"),
        operator.truediv: ("mul(a, reciprocal(b))", "scale(a, 1.0 / b)",
                           "scale(reciprocal(b), a)"),
    }

    def _binary(op, bodies):
        """Overload ``op`` with its three implementations per family."""
        implementations = {f.jet: [_function("impl", "a, b", body, f.helpers) for body in bodies]
                           for f in _FAMILIES.values()}

        @overload(op)
        def _overload(a, b):
            fa, fb = _of(a), _of(b)
            if fa is not None and fa is fb:
                return implementations[fa.jet][0]
            if fa is not None and _number(b):
                return implementations[fa.jet][1]
            if fb is not None and _number(a):
                return implementations[fb.jet][2]
            return None

    for _op, _bodies in _BINARY.items():
        _binary(_op, _bodies)

    def _unary(op, derivatives):
        """Overload ``op`` for a jet: ``derivatives(v) -> (f(v), f'(v), f''(v))``."""
        inner = numba.njit(inline="always")(derivatives)

        def applied(f: Family):
            chain_ = f.chain

            def apply(a):
                v, d1, d2 = inner(a.v)
                return chain_(a, v, d1, d2)
            return apply

        @overload(op)
        def _overload(a):
            f = _of(a)
            return None if f is None else applied(f)

    _unary(operator.neg, lambda v: (-v, -1.0, 0.0))
    _unary(abs, lambda v: (abs(v), 1.0 if v > 0 else (-1.0 if v < 0 else 0.0), 0.0))
    _unary(math.sin, lambda v: (math.sin(v), math.cos(v), -math.sin(v)))
    _unary(math.cos, lambda v: (math.cos(v), -math.sin(v), -math.cos(v)))
    _unary(math.atan, lambda v: (math.atan(v), 1.0 / (1.0 + v * v),
                                 -2.0 * v / (1.0 + v * v) ** 2))
    _unary(math.sqrt, lambda v: (math.sqrt(v), 0.5 / math.sqrt(v), -0.25 / (v * math.sqrt(v))))
    _unary(math.exp, lambda v: (math.exp(v), math.exp(v), math.exp(v)))
    _unary(math.log, lambda v: (math.log(v), 1.0 / v, -1.0 / (v * v)))

    @overload(operator.pow)
    def _power(a, p):
        f = _of(a)
        if f is None or not _number(p):
            return None
        chain_ = f.chain
        return lambda a, p: chain_(a, a.v ** p, p * a.v ** (p - 1), p * (p - 1) * a.v ** (p - 2))

    @overload(seeds_like)
    def _seeds_like_overload(a, values):
        f = _of(a)
        if f is None or len(values) != f.n:
            return None
        seeds_of = f.helpers["seeds_of"]
        return lambda a, values: seeds_of(values)

    @overload(chain)
    def _chain_overload(a, v, d1, d2):
        f = _of(a)
        if f is None:
            return None
        chain_ = f.chain
        return lambda a, v, d1, d2: chain_(a, v, d1, d2)
else:                                                  # pragma: no cover
    NOMINAL = PATH = NOMINAL_FIRST = None
