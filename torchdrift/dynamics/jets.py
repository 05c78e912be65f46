"""Forward-mode first and second derivatives by operator overloading ("jets").

The nominal model is written once against a math namespace ``xp`` (``torch``, or
``casadi`` for the IPOPT baseline). With :data:`jet_math` as that namespace and
:class:`Jet` inputs, the same code returns every quantity with its gradient and Hessian
with respect to ``n`` seed variables, as plain elementwise tensor arithmetic: no autograd
graph, so it runs inside ``torch.compile`` (where it fuses into a few loops) as well as
eagerly.

Shapes: a jet of ``n`` seeds has value ``v [*P]``, gradient ``g [*P, n]`` and Hessian
``h [*P, n, n]`` (``None`` for first order only), tensors or (for the solver's NumPy
path on the CPU, :mod:`torchdrift.dynamics.backends`) NumPy arrays. Constants (Python
numbers or arrays broadcasting against ``v``) mix freely with jets.
"""

from __future__ import annotations

import numpy as np
import torch

from torchdrift.dynamics.backends import numpy_math


def _lift(c, k: int):
    """A constant viewed against a jet's ``g`` (``k = 1``) or ``h`` (``k = 2``)."""
    return c.reshape(*c.shape, *(1,) * k) if isinstance(c, (torch.Tensor, np.ndarray)) else c


def _namespace(a):
    """The math namespace of an array: NumPy's (:data:`numpy_math`) or torch."""
    return numpy_math if isinstance(a, (np.ndarray, np.generic)) else torch


def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a[..., :, None] * b[..., None, :]


class Jet:
    """A value with its derivatives with respect to the seed variables.

    Attributes:
        v: ``[*P]`` value.
        g: ``[*P, n]`` gradient.
        h: ``[*P, n, n]`` Hessian, or ``None`` (first-order jets).
    """

    __slots__ = ("g", "h", "v")
    __array_ufunc__ = None       # NumPy's operators defer to the jet's (``array * jet``)

    def __init__(self, v: torch.Tensor, g: torch.Tensor, h: torch.Tensor | None = None):
        self.v, self.g, self.h = v, g, h

    @staticmethod
    def seeds(z: torch.Tensor, second_order: bool = False) -> list[Jet]:
        """One jet per component of ``z [*P, n]`` (a tensor or a NumPy array), seeded with
        the unit vectors."""
        n, lead = z.shape[-1], z.shape[:-1]
        if isinstance(z, np.ndarray):
            eye = np.eye(n, dtype=z.dtype)
            zero_h = np.zeros((*lead, n, n), z.dtype) if second_order else None
            return [Jet(z[..., i], np.broadcast_to(eye[i], (*lead, n)), zero_h)
                    for i in range(n)]
        eye = torch.eye(n, dtype=z.dtype, device=z.device)
        zero_h = z.new_zeros(*lead, n, n) if second_order else None
        return [Jet(z[..., i], eye[i].expand(*lead, n), zero_h) for i in range(n)]

    def _chain(self, v, d1, d2) -> Jet:
        """``f(self)`` from ``f``'s value and first and second derivatives at ``self.v``."""
        g = d1[..., None] * self.g
        h = None if self.h is None else (d1[..., None, None] * self.h
                                         + d2[..., None, None] * _outer(self.g, self.g))
        return Jet(v, g, h)

    def __add__(self, o) -> Jet:
        if isinstance(o, Jet):
            return Jet(self.v + o.v, self.g + o.g, None if self.h is None else self.h + o.h)
        return Jet(self.v + o, self.g, self.h)

    __radd__ = __add__

    def __neg__(self) -> Jet:
        return Jet(-self.v, -self.g, None if self.h is None else -self.h)

    def __sub__(self, o) -> Jet:
        return self + (-o)

    def __rsub__(self, o) -> Jet:
        return (-self) + o

    def __mul__(self, o) -> Jet:
        if isinstance(o, Jet):
            h = None
            if self.h is not None:
                cross = _outer(self.g, o.g)
                h = (self.v[..., None, None] * o.h + o.v[..., None, None] * self.h
                     + cross + cross.swapaxes(-1, -2))
            return Jet(self.v * o.v, self.v[..., None] * o.g + o.v[..., None] * self.g, h)
        return Jet(self.v * o, self.g * _lift(o, 1),
                   None if self.h is None else self.h * _lift(o, 2))

    __rmul__ = __mul__

    def reciprocal(self) -> Jet:
        inv = 1 / self.v
        return self._chain(inv, -inv * inv, 2 * inv * inv * inv)

    def __truediv__(self, o) -> Jet:
        return self * (o.reciprocal() if isinstance(o, Jet) else 1 / o)

    def __rtruediv__(self, o) -> Jet:
        return self.reciprocal() * o

    def __pow__(self, p: int) -> Jet:
        if p != 2:
            raise NotImplementedError("jets implement x ** 2 only")
        return self * self

    def __abs__(self) -> Jet:
        xp = _namespace(self.v)
        s = xp.sign(self.v)
        return self._chain(abs(self.v), s, xp.zeros_like(s))


class JetMath:
    """The math namespace of jets: ``sin, cos, atan, sqrt, exp, log`` (torch's or NumPy's
    for plain arrays); a jet's value may be a tensor or a NumPy array."""

    @staticmethod
    def sin(a):
        if not isinstance(a, Jet):
            return _namespace(a).sin(a)
        xp = _namespace(a.v)
        s, c = xp.sin(a.v), xp.cos(a.v)
        return a._chain(s, c, -s)

    @staticmethod
    def cos(a):
        if not isinstance(a, Jet):
            return _namespace(a).cos(a)
        xp = _namespace(a.v)
        s, c = xp.sin(a.v), xp.cos(a.v)
        return a._chain(c, -s, -c)

    @staticmethod
    def atan(a):
        if not isinstance(a, Jet):
            return _namespace(a).atan(a)
        d = 1 / (1 + a.v * a.v)
        return a._chain(_namespace(a.v).atan(a.v), d, -2 * a.v * d * d)

    @staticmethod
    def sqrt(a):
        if not isinstance(a, Jet):
            return _namespace(a).sqrt(a)
        s = _namespace(a.v).sqrt(a.v)
        return a._chain(s, 0.5 / s, -0.25 / (s * a.v))

    @staticmethod
    def exp(a):
        if not isinstance(a, Jet):
            return _namespace(a).exp(a)
        e = _namespace(a.v).exp(a.v)
        return a._chain(e, e, e)

    @staticmethod
    def log(a):
        if not isinstance(a, Jet):
            return _namespace(a).log(a)
        inv = 1 / a.v
        return a._chain(_namespace(a.v).log(a.v), inv, -inv * inv)


jet_math = JetMath()
"""The namespace to pass as ``xp`` to model code written for ``torch``/``casadi``."""
