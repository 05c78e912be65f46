"""The Riccati recursion of two-input problems as machine code (numba), for the CPU.

The NumPy recursion of :func:`~torchdrift.control.ilqr.riccati` pays ~2-4 us of dispatch for
each of its ~35 array ops per stage; compiled, a stage of the drift OCP's size (``nz = 8``
or ``11``, two inputs) is a few hundred floating-point operations. Same algorithm and
outputs as :func:`~torchdrift.control.ilqr._riccati` (the closed-form ``2 x 2`` solve, the
free-input mask, the DDP term, ``nan_to_num`` of the gains); used for ``float64`` arrays
where numba imports (:data:`AVAILABLE`), else the NumPy recursion runs. Compiled on first
use and cached on disk (numba's ``cache=True``).
"""

from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:                                   # pragma: no cover - numba is a dependency
    numba = None

AVAILABLE = numba is not None
"""Whether the compiled recursion can run (numba imports)."""

_MAX = np.finfo(np.float64).max


def riccati_two_inputs(F, lj, ljj, vx, vxx, mu, free, Czz):
    """:func:`~torchdrift.control.ilqr._riccati` of ``float64`` NumPy arrays with ``m = 2``
    (``free``, ``Czz``: ``None`` for none); returns ``k, K, dV1, dV2, bad, Q_u, costates``."""
    B, N, nj = F.shape[0], F.shape[1], F.shape[3]
    if free is None:
        free = np.ones((B, N, 2))
    if Czz is None:
        Czz = np.zeros((B, N, nj, nj))
    return _kernel(*(np.ascontiguousarray(a) for a in (F, lj, ljj, vx, vxx, mu, free, Czz)))


def _recursion(F, lj, ljj, vx, vxx, mu, free, Czz):
    B, N, nz, nj = F.shape
    n = nz - 2
    G = np.empty((B, N, 2, 1 + nz))
    Qu = np.empty((B, N, 2))
    Quu = np.empty((B, N, 2, 2))
    costates = np.empty((B, N, n))
    bad = np.zeros(B, dtype=np.bool_)
    Qj = np.empty(nj)
    Qjj = np.empty((nj, nj))
    VF = np.empty((nz, nj))
    H = np.empty((2, 1 + nz))
    W = np.empty((nz, 1 + nz))
    for b in range(B):
        Vx = vx[b].copy()
        Vxx = vxx[b].copy()
        for i in range(N - 1, -1, -1):
            Fi = F[b, i]
            for c in range(nj):                                # Q = l + F^T V, F^T V F
                s = lj[b, i, c]
                for r in range(nz):
                    s += Fi[r, c] * Vx[r]
                Qj[c] = s
            for r in range(nz):
                for c in range(nj):
                    s = 0.0
                    for q in range(nz):
                        s += Vxx[r, q] * Fi[q, c]
                    VF[r, c] = s
            for r in range(nj):
                for c in range(nj):
                    s = ljj[b, i, r, c] + Czz[b, i, r, c]
                    for q in range(nz):
                        s += Fi[q, r] * VF[q, c]
                    Qjj[r, c] = s
            for r in range(n):
                costates[b, i, r] = Vx[r]
            for r in range(2):                                 # H = [Q_u Q_uz]
                H[r, 0] = Qj[nz + r]
                for c in range(nz):
                    H[r, 1 + c] = Qjj[nz + r, c]
            f0, f1 = free[b, i, 0], free[b, i, 1]
            a = (Qjj[nz, nz] + mu[b]) * f0 * f0 + (1 - f0)
            o = Qjj[nz, nz + 1] * f0 * f1
            d = (Qjj[nz + 1, nz + 1] + mu[b]) * f1 * f1 + (1 - f1)
            det = a * d - o * o
            if a <= 0 or det <= 0:
                bad[b] = True
            for c in range(1 + nz):                            # G = -M^-1 (free * H)
                h0, h1 = f0 * H[0, c], f1 * H[1, c]
                G[b, i, 0, c] = -(d * h0 - o * h1) / det
                G[b, i, 1, c] = -(a * h1 - o * h0) / det
            # W = K^T (Q_uu G + H) + Q_uz^T G
            for r in range(nz):
                for c in range(1 + nz):
                    s = 0.0
                    for p in range(2):
                        t = H[p, c]
                        for q in range(2):
                            t += Qjj[nz + p, nz + q] * G[b, i, q, c]
                        s += G[b, i, p, 1 + r] * t + Qjj[nz + p, r] * G[b, i, p, c]
                    W[r, c] = s
            for r in range(nz):
                Vx[r] = Qj[r] + W[r, 0]
            for r in range(nz):
                for c in range(r, nz):
                    v = 0.5 * (Qjj[r, c] + W[r, 1 + c] + Qjj[c, r] + W[c, 1 + r])
                    Vxx[r, c] = v
                    Vxx[c, r] = v
            for p in range(2):
                Qu[b, i, p] = Qj[nz + p]
                for q in range(2):
                    Quu[b, i, p, q] = Qjj[nz + p, nz + q]
    for b in range(B):                                         # nan_to_num of the gains
        for i in range(N):
            for p in range(2):
                for c in range(1 + nz):
                    g = G[b, i, p, c]
                    if np.isnan(g):
                        G[b, i, p, c] = 0.0
                    elif g > _MAX:
                        G[b, i, p, c] = _MAX
                    elif g < -_MAX:
                        G[b, i, p, c] = -_MAX
    k = G[..., 0].copy()
    K = G[..., 1:].copy()
    dV1 = np.zeros(B)
    dV2 = np.zeros(B)
    for b in range(B):
        for i in range(N):
            for p in range(2):
                dV1[b] += k[b, i, p] * Qu[b, i, p]
                for q in range(2):
                    dV2[b] += 0.5 * k[b, i, p] * Quu[b, i, p, q] * k[b, i, q]
    return k, K, dV1, dV2, bad, Qu, costates


_kernel = numba.njit(cache=True)(_recursion) if AVAILABLE else None
