"""The Riccati recursion of two-input problems and the closed-loop rollouts as machine code
(numba), for the CPU.

The NumPy recursion of :func:`~torchdrift.control.ilqr.riccati` pays ~2-4 us of dispatch for
each of its ~35 array ops per stage; compiled, a stage of the drift OCP's size (``nz = 8``
or ``11``, two inputs) is a few hundred floating-point operations. Same algorithm and
outputs as :func:`~torchdrift.control.ilqr._riccati` (the closed-form ``2 x 2`` solve, the
free-input mask, the DDP term, ``nan_to_num`` of the gains), over dense blocks of the
states that are not inert (:func:`_inert`: the belief's variances under a model with no
residual); used for ``float64`` arrays where numba imports (:data:`AVAILABLE`), else the
NumPy recursion runs. Compiled on first use and cached on disk (numba's ``cache=True``).
:func:`lq_backward` assembles the cost's expansion and the augmented Jacobians in the same
call, row by row, :func:`masked_embedding` the DDP term (their torch assembly cost as much
as the recursion).

The rollouts (:func:`closed_loop_rollout`: every line-search candidate of every iteration)
run the models' compiled belief step (:mod:`torchdrift.dynamics.compiled`) with the gains
and the box in one loop: ~70 NumPy calls a stage become a few hundred floating-point
operations. :func:`line_search` is the whole line search of an iteration in one call (the
candidates' rollouts, their costs, the choice and the LM schedule), the same algorithm as
:func:`~torchdrift.control.ilqr.line_search`, whose ~50 small torch ops cost more than
the rollouts.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchdrift.dynamics.backends import numpy_ready, run_kernel
from torchdrift.dynamics.compiled import belief_step, compiled_model, model_row

try:
    import numba
except ImportError:                                   # pragma: no cover - numba is a dependency
    numba = None

AVAILABLE = numba is not None
"""Whether the compiled recursion can run (numba imports)."""

_MAX = np.finfo(np.float64).max


def riccati_two_inputs(F, lj, ljj, vx, vxx, mu, free, Czz):
    """:func:`~torchdrift.control.ilqr._riccati` of ``float64`` NumPy arrays with ``m = 2``
    (``free``, ``Czz``: ``None`` for none); returns ``k, K, dV1, dV2, bad, Q_u, costates``
    (``None`` where the kernel does not compile: see
    :func:`~torchdrift.dynamics.backends.run_kernel`)."""
    B, N, nj = F.shape[0], F.shape[1], F.shape[3]
    if free is None:
        free = np.ones((B, N, 2))
    if Czz is None:
        Czz = np.zeros((0, N, nj, nj))
    return run_kernel(_kernel, *(np.ascontiguousarray(a)
                                 for a in (F, lj, ljj, vx, vxx, mu, free, Czz)))


def _inert(F, ljj, Czz, vxx, src, b, n, ddp):
    """``[nz]`` flags of the inert states of row ``src`` of ``F, ljj, vxx`` (row ``b`` of
    ``Czz``, read where ``ddp``): ``j < n`` whose ``F`` row and column are
    ``e_j`` at every stage (held; nothing acts on it, it acts on nothing) and that no cost,
    DDP or terminal term couples to another (e.g. the belief's variances under a model with
    no learned residual). Such a state's costate is its gradients summed and its gains are
    zero: :func:`_row` leaves it out of the products (the same bits: its terms in the
    others are zeros)."""
    N, nz, nj = F.shape[1], F.shape[2], F.shape[3]
    inert = np.zeros(nz, dtype=np.bool_)
    for j in range(n):
        ok = True
        for c in range(nz):
            if c != j and (vxx[src, j, c] != 0.0 or vxx[src, c, j] != 0.0):
                ok = False
        i = 0
        while ok and i < N:
            for c in range(nj):
                unit = 1.0 if c == j else 0.0
                if (F[src, i, j, c] != unit or (c < nz and F[src, i, c, j] != unit)
                        or (c != j and (ljj[src, i, j, c] != 0.0 or ljj[src, i, c, j] != 0.0))
                        or (ddp and (Czz[b, i, j, c] != 0.0 or Czz[b, i, c, j] != 0.0))):
                    ok = False
                    break
            i += 1
        inert[j] = ok
    return inert


def _buffers(B: int, N: int, nz: int, nj: int):
    """The recursion's outputs ``(G, Q_u, Q_uu, costates, bad)`` for ``B`` rows and its
    per-stage scratch."""
    n = nz - 2
    out = (np.zeros((B, N, 2, 1 + nz)), np.empty((B, N, 2)), np.empty((B, N, 2, 2)),
           np.empty((B, N, n)), np.zeros(B, dtype=np.bool_))
    # the dense blocks over the states that are not inert (and the inputs): F, V F, Q_zz,
    # T, W, V_zz; Q_z, V_z; the active states' indices alone and with the inputs
    work = (np.empty((nz, nj)), np.empty((nz, nj)), np.empty((nj, nj)),
            np.empty((2, 1 + nz)), np.empty((nz, 1 + nz)), np.empty((nz, nz)),
            np.empty(nj), np.empty(nz), np.empty(nz, dtype=np.int64),
            np.empty(nj, dtype=np.int64))
    return out, work


def _recursion(F, lj, ljj, vx, vxx, mu, free, Czz):
    B, N, nz, nj = F.shape
    out, work = _buffers(B, N, nz, nj)
    for b in range(B):
        _row(F, lj, ljj, vx, vxx, mu, free, Czz, b, b, out, work,
             1.0 if Czz.shape[0] > 0 else 0.0)
    return _gains(out)


def _row(F, lj, ljj, vx, vxx, mu, free, Czz, src, b, out, work, ddp):
    """The recursion of one row: row ``src`` of ``F, lj, ljj, vx, vxx`` (an array of the
    whole batch, or of one row assembled for it), row ``b`` of ``mu, free, Czz`` (the DDP
    term, added times ``ddp``: 0 none, 1 all of it) and of the outputs ``out``
    (:func:`_buffers`), over the
    states that are not inert, gathered into dense blocks (``F``'s zeros among them add
    exact zeros: each sum keeps its terms' order, q ascending, and its bits)."""
    G, Qu, Quu, costates, bad = out
    Fc, VF, Qjj, T, W, Vxxc, Qj, Vxc, az, aj = work
    N, nz = F.shape[1], F.shape[2]
    n = nz - 2
    inert = _inert(F, ljj, Czz, vxx, src, b, n, ddp != 0.0)
    na = 0
    for q in range(nz):
        if not inert[q]:
            az[na] = q
            aj[na] = q
            na += 1
    aj[na], aj[na + 1] = nz, nz + 1
    nja = na + 2
    Vx = vx[src].copy()                     # every state's (the inert ones' summed)
    for ra in range(na):
        Vxc[ra] = Vx[az[ra]]
        for ca in range(na):
            Vxxc[ra, ca] = vxx[src, az[ra], az[ca]]
    u0, u1 = na, na + 1                     # the inputs in the dense blocks
    for i in range(N - 1, -1, -1):
        for qa in range(na):
            q = az[qa]
            for ca in range(nja):
                Fc[qa, ca] = F[src, i, q, aj[ca]]
        # Q = l + F^T V, F^T V F (dense over the active states, q ascending)
        for ca in range(nja):
            s = lj[src, i, aj[ca]]
            for qa in range(na):
                s += Fc[qa, ca] * Vxc[qa]
            Qj[ca] = s
        for ra in range(na):
            for ca in range(nja):
                s = 0.0
                for qa in range(na):
                    s += Vxxc[ra, qa] * Fc[qa, ca]
                VF[ra, ca] = s
        for ra in range(nja):
            r = aj[ra]
            for ca in range(nja):
                c = aj[ca]
                s = ljj[src, i, r, c] + ddp * Czz[b, i, r, c] if ddp != 0.0 else \
                    ljj[src, i, r, c]
                for qa in range(na):
                    s += Fc[qa, ra] * VF[qa, ca]
                Qjj[ra, ca] = s
        for r in range(n):
            costates[b, i, r] = Vx[r]
        f0, f1 = free[b, i, 0], free[b, i, 1]
        a = (Qjj[u0, u0] + mu[b]) * f0 * f0 + (1 - f0)
        o = Qjj[u0, u1] * f0 * f1
        d = (Qjj[u1, u1] + mu[b]) * f1 * f1 + (1 - f1)
        det = a * d - o * o
        if a <= 0 or det <= 0:
            bad[b] = True
        # G = -M^-1 (free * H), H = [Q_u Q_uz]; column 0 the feedforward, 1 + ca state az[ca]
        for ca in range(na + 1):
            if ca == 0:
                h0, h1 = f0 * Qj[u0], f1 * Qj[u1]
                c = 0
            else:
                h0, h1 = f0 * Qjj[u0, ca - 1], f1 * Qjj[u1, ca - 1]
                c = 1 + az[ca - 1]
            G[b, i, 0, c] = -(d * h0 - o * h1) / det
            G[b, i, 1, c] = -(a * h1 - o * h0) / det
        # W = K^T T + Q_uz^T G, T = Q_uu G + H
        for p in range(2):
            up = na + p
            for ca in range(na + 1):
                c = 0 if ca == 0 else 1 + az[ca - 1]
                t = Qj[up] if ca == 0 else Qjj[up, ca - 1]
                for q in range(2):
                    t += Qjj[up, na + q] * G[b, i, q, c]
                T[p, ca] = t
        for ra in range(na):
            r = az[ra]
            for ca in range(na + 1):
                c = 0 if ca == 0 else 1 + az[ca - 1]
                s = 0.0
                for p in range(2):
                    s += G[b, i, p, 1 + r] * T[p, ca] + Qjj[na + p, ra] * G[b, i, p, c]
                W[ra, ca] = s
        for r in range(nz):                 # an inert state's: its gradient added
            if inert[r]:
                Vx[r] = lj[src, i, r] + Vx[r]
        for ra in range(na):
            Vx[az[ra]] = Qj[ra] + W[ra, 0]
            Vxc[ra] = Vx[az[ra]]
        for ra in range(na):
            for ca in range(ra, na):
                v = 0.5 * (Qjj[ra, ca] + W[ra, 1 + ca] + Qjj[ca, ra] + W[ca, 1 + ra])
                Vxxc[ra, ca] = v
                Vxxc[ca, ra] = v
        for p in range(2):
            Qu[b, i, p] = Qj[na + p]
            for q in range(2):
                Quu[b, i, p, q] = Qjj[na + p, na + q]


def _gains(out):
    """``k, K, dV1, dV2, bad, Q_u, costates`` from the recursion's outputs (the gains
    ``nan_to_num``-ed)."""
    G, Qu, Quu, costates, bad = out
    B, N, nz = G.shape[0], G.shape[1], G.shape[3] - 1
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


if AVAILABLE:
    _inert, _buffers, _row, _gains = (numba.njit(cache=True)(f)
                                      for f in (_inert, _buffers, _row, _gains))
    _kernel = numba.njit(cache=True)(_recursion)
else:                                                  # pragma: no cover
    _kernel = None


def closed_loop_rollout(step, x0: torch.Tensor, x: torch.Tensor, u: torch.Tensor,
                        u_base: torch.Tensor, K: torch.Tensor, box=None):
    """:func:`~torchdrift.control.ilqr.closed_loop_rollout` compiled where the dynamics of
    the bound ``step`` have a compiled twin
    (:func:`~torchdrift.dynamics.compiled.compiled_model`) and two inputs; ``None``
    otherwise (the caller's NumPy or torch path runs).

    ``box``: an :class:`~torchdrift.control.ocp.InputBox` (``lo, hi``: ``[2]`` or ``[B, 2]``)
    or ``None``.
    """
    if not AVAILABLE or u.shape[-1] != 2 or torch.compiler.is_compiling():
        return None
    tensors = (x0, x, u, u_base, K) if box is None else (x0, x, u, u_base, K, box.lo, box.hi)
    model = compiled_model(getattr(step, "__self__", None), x.shape[0], *tensors)
    if model is None:
        return None
    B, n, N = x.shape[0], x.shape[-1], u.shape[1]
    lead = x0.shape[:-1]
    if box is None:
        lo, hi = np.full((B, 2), -np.inf), np.full((B, 2), np.inf)
    else:
        lo, hi = (np.broadcast_to(t.numpy(), (B, 2)) for t in (box.lo, box.hi))
    arrays = [np.ascontiguousarray(a) for a in (
        x0.numpy().reshape(B, -1, n), x.numpy(), u.numpy(), u_base.numpy().reshape(B, -1, N, 2),
        K.numpy(), lo, hi)]
    out = run_kernel(_rollout_kernel, *arrays, model)
    if out is None:
        return None
    xs, us = out
    return (torch.from_numpy(xs.reshape(*lead, N + 1, n)),
            torch.from_numpy(us.reshape(*lead, N, 2)))


def _rollout(x0, x, u, u_base, K, lo, hi, model):
    """``x0 [B, S, n]``, ``x [B, N+1, n]``, ``u [B, N, 2]``, ``u_base [B, S, N, 2]``,
    ``K [B, N, 2, n+2]``, ``lo, hi [B, 2]`` and the
    :class:`~torchdrift.dynamics.compiled.CompiledModel` -> ``xs [B, S, N+1, n]``,
    ``us [B, S, N, 2]`` (the clamp keeps NaN, as NumPy's)."""
    B, S, n = x0.shape
    N = u.shape[1]
    xs = np.empty((B, S, N + 1, n))
    us = np.empty((B, S, N, 2))
    dz = np.empty(n + 2)
    for b in range(B):
        row = model_row(model, b)
        for s in range(S):
            _closed_loop(x0[b, s], x[b], u[b], u_base[b, s], K[b], lo[b], hi[b], row, dz,
                         xs[b, s], us[b, s])
    return xs, us


def _closed_loop(x0, x, u, u_base, K, lo, hi, row, dz, xs, us):
    """One row's closed-loop rollout into ``xs [N+1, n]``, ``us [N, 2]`` (``dz [n+2]``:
    scratch)."""
    n, N = x0.shape[0], u.shape[0]
    xs[0] = x0
    dz[n], dz[n + 1] = 0.0, 0.0
    for i in range(N):
        for j in range(n):
            dz[j] = xs[i, j] - x[i, j]
        for p in range(2):
            v = u_base[i, p]
            for c in range(n + 2):
                v += K[i, p, c] * dz[c]
            if v > hi[p]:
                v = hi[p]
            if v < lo[p]:
                v = lo[p]
            us[i, p] = v
        for p in range(2):
            dz[n + p] = us[i, p] - u[i, p]
        belief_step(xs[i], us[i], row, xs[i + 1])


_closed_loop = numba.njit(cache=True, error_model="numpy")(_closed_loop) if AVAILABLE else None
_rollout_kernel = numba.njit(cache=True, error_model="numpy")(_rollout) if AVAILABLE else None


def line_search(step, cost, settings, x: torch.Tensor, u: torch.Tensor, J, k, K, dV1, dV2,
                bad, mu, delta, gain, flags):
    """:func:`~torchdrift.control.ilqr.line_search` compiled (same arguments and returns),
    where the dynamics of ``step`` have a compiled twin, two inputs and a cost whose weights
    are ``[n]`` vectors; ``None`` otherwise (the torch line search runs)."""
    if not AVAILABLE or u.shape[-1] != 2 or torch.compiler.is_compiling():
        return None
    model = compiled_model(getattr(step, "__self__", None), x.shape[0], x, u, J, k, K, dV1,
                           dV2, mu, delta, gain, *_cost_tensors(cost))
    packed = None if model is None else _cost_arrays(cost, x, u)
    if packed is None:
        return None
    st = settings
    out = run_kernel(
        _line_search_kernel,
        _f64(x), _f64(u), _f64(J), _f64(k), _f64(K), _f64(dV1), _f64(dV2), bad.numpy(),
        _f64(mu), _f64(delta), _f64(gain), *(f.numpy() for f in flags),
        np.asarray(st.step_sizes, dtype=np.float64),
        (st.tol, st.accept_ratio, st.mu_factor, st.mu_min, st.mu_max, st.second_order_switch,
         float(st.step_extensions)),
        packed, model)
    if out is None:
        return None
    x, u, J, mu, delta, gain, converged, failed, near = (torch.from_numpy(a) for a in out)
    return x, u, J, mu, delta, gain, (converged, failed, near), ~(converged | failed)


def lq_backward(A: torch.Tensor, Bm: torch.Tensor, cost, x: torch.Tensor, u: torch.Tensor,
                mu: torch.Tensor, free: torch.Tensor | None, Czz: torch.Tensor | None,
                retry: torch.Tensor | None = None, damping: tuple[float, ...] = ()):
    """:func:`~torchdrift.control.ilqr.lq_backward` compiled (same arguments and returns as
    NumPy arrays): the cost's expansion, the augmented Jacobians and the recursion in one
    call, for ``float64`` CPU tensors, two inputs and a cost whose weights are ``[n]``
    vectors; ``None`` otherwise (the torch assembly runs; measured: its ~25 small ops cost
    as much as the recursion itself). A row of ``retry [B]`` (bool) whose ``Q_uu`` the DDP
    term makes indefinite is run again at once, alone, with the term times each factor of
    ``damping`` in turn, then without it (Gauss-Newton), until one is definite."""
    if not AVAILABLE or Bm.shape[-1] != 2:
        return None
    ready = _float64_cpu(A, Bm, x, u, mu, free, Czz) and numpy_ready(retry)
    packed = _cost_arrays(cost, x, u) if ready else None
    if packed is None:
        return None
    B, N, n = A.shape[0], A.shape[1], A.shape[-1]
    free_ = np.ones((B, N, 2)) if free is None else _f64(free)
    Czz_ = np.zeros((0, N, n + 4, n + 4)) if Czz is None else _f64(Czz)
    retry_ = np.zeros(B, dtype=np.bool_) if retry is None else \
        np.ascontiguousarray(retry.numpy(), dtype=np.bool_)
    return run_kernel(_lq_kernel, _f64(A), _f64(Bm), _f64(x), _f64(u), packed, _f64(mu),
                      free_, Czz_, retry_, np.array([*damping, 0.0], dtype=np.float64))


def masked_embedding(H: torch.Tensor, m: int, mask: torch.Tensor):
    """:func:`~torchdrift.control.ilqr.embed_hessian` of ``H [B, T, k, k]`` times the
    per-scenario ``mask [B]`` in one call (``float64`` CPU tensors; else ``None``): the
    DDP term of :func:`~torchdrift.control.ilqr.linearize`."""
    if not AVAILABLE or not (_float64_cpu(H) and numpy_ready(mask)):
        return None
    out = run_kernel(_embedding_kernel, _f64(H.reshape(H.shape[0], -1, *H.shape[-2:])), m,
                     np.ascontiguousarray(mask.numpy(), dtype=np.float64))
    return None if out is None else torch.from_numpy(out.reshape(
        *H.shape[:-2], *out.shape[-2:]))


def _embedding(H, m, mask):
    """The kernel of :func:`masked_embedding`: ``H [B, T, k, k]`` -> ``[B, T, k+m, k+m]``."""
    B, T, k = H.shape[0], H.shape[1], H.shape[2]
    n = k - m
    out = np.zeros((B, T, k + m, k + m))
    for b in range(B):
        for t in range(T):
            for i in range(k):
                r = i if i < n else i + m              # [x; u] -> [x; p; u]
                for j in range(k):
                    out[b, t, r, j if j < n else j + m] = H[b, t, i, j] * mask[b]
    return out


def _float64_cpu(*tensors: torch.Tensor | None) -> bool:
    """Whether the tensors (``None`` entries ignored) are ``float64`` and NumPy may read
    them (:func:`~torchdrift.dynamics.backends.numpy_ready`: CPU, no gradient, not traced)."""
    return numpy_ready(*tensors) and all(t is None or t.dtype == torch.float64
                                         for t in tensors)


def _f64(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.numpy(), dtype=np.float64)


def _cost_tensors(cost):
    """The tensors of a :class:`~torchdrift.control.ilqr.QuadraticCost` (``None`` left out)."""
    optional = (cost.P, cost.u_prev, cost.penalty, cost.penalty_target)
    return (cost.Q, cost.q, cost.Qf, cost.qf, cost.R, cost.x_target, cost.u_target,
            *(t for t in optional if t is not None))


def _cost_arrays(cost, x: torch.Tensor, u: torch.Tensor):
    """A :class:`~torchdrift.control.ilqr.QuadraticCost` as the tuple the kernels read
    (``Q, q, Qf, qf, R, P, x_target, u_target, u_prev, has_prev, penalty [B, 2],
    penalty_target, has_P, has_penalty``; absent terms zero), or ``None`` where its weights
    are not ``[n]`` vectors (or ``R`` not ``[2]``) or its tensors not ``float64`` CPU ones
    NumPy can read."""
    B, N, n = x.shape[0], u.shape[1], x.shape[-1]
    if (any(w.shape != (n,) for w in (cost.Q, cost.q, cost.Qf, cost.qf))
            or cost.R.shape != (2,) or (cost.P is not None and cost.P.shape != (2,))
            or not _float64_cpu(*_cost_tensors(cost))):
        return None
    zeros = np.zeros((B, 2))
    penalty = zeros if cost.penalty is None else np.broadcast_to(
        cost.penalty.numpy().reshape(-1, 2), (B, 2))
    return (_f64(cost.Q), _f64(cost.q), _f64(cost.Qf), _f64(cost.qf), _f64(cost.R),
            np.zeros(2) if cost.P is None else _f64(cost.P), _f64(cost.x_target),
            _f64(cost.u_target), zeros if cost.u_prev is None else _f64(cost.u_prev),
            cost.u_prev is not None, np.ascontiguousarray(penalty, dtype=np.float64),
            np.zeros((B, N, 2)) if cost.penalty_target is None else _f64(cost.penalty_target),
            cost.P is not None, cost.penalty is not None)


def _lq_parts(A, Bm, x, u, cost, b, F, lj, ljj, vx, vxx):
    """:meth:`~torchdrift.control.ilqr.QuadraticCost.expansion` and
    :func:`~torchdrift.control.ilqr.augment` of row ``b`` (the same arithmetic, term by
    term) into the one-row arrays ``F, lj, ljj, vx, vxx`` (``[1, ...]``; the entries it
    does not write stay as they are: zeros)."""
    (Q, q, Qf, qf, R, P, x_target, u_target, u_prev, has_prev, penalty, penalty_target,
     has_P, has_penalty) = cost
    N, n = A.shape[1], A.shape[2]
    nz = n + 2
    for i in range(N):
        for r in range(n):
            for c in range(n):
                F[0, i, r, c] = A[b, i, r, c]
            for p in range(2):
                F[0, i, r, nz + p] = Bm[b, i, r, p]
        F[0, i, n, nz] = 1.0
        F[0, i, n + 1, nz + 1] = 1.0
        for j in range(n):
            lj[0, i, j] = 2.0 * Q[j] * (x[b, i, j] - x_target[b, i, j]) + q[j]
            ljj[0, i, j, j] = 2.0 * Q[j]
        for p in range(2):
            lu = 2.0 * R[p] * (u[b, i, p] - u_target[b, i, p])
            luu = 2.0 * R[p]
            if has_penalty:
                lu = lu + 2.0 * penalty[b, p] * (u[b, i, p] - penalty_target[b, i, p])
                luu = luu + 2.0 * penalty[b, p]
            Pp = P[p] if has_P and (i > 0 or has_prev) else 0.0  # no u_{-1}: no term
            if i > 0:
                du = u[b, i, p] - u[b, i - 1, p]
            elif has_prev:
                du = u[b, 0, p] - u_prev[b, p]
            else:
                du = 0.0
            lj[0, i, n + p] = -2.0 * Pp * du
            lj[0, i, nz + p] = lu + 2.0 * Pp * du
            ljj[0, i, n + p, n + p] = 2.0 * Pp
            ljj[0, i, nz + p, nz + p] = luu + 2.0 * Pp
            ljj[0, i, n + p, nz + p] = -2.0 * Pp
            ljj[0, i, nz + p, n + p] = -2.0 * Pp
    for j in range(n):
        vx[0, j] = 2.0 * Qf[j] * (x[b, N, j] - x_target[b, N, j]) + qf[j]
        vxx[0, j, j] = 2.0 * Qf[j]


def _lq(A, Bm, x, u, cost, mu, free, Czz, retry, damping):
    """The kernel of :func:`lq_backward`, row by row: each row's expansion assembled into
    one-row arrays that the recursion reads while they are in cache (assembled for the
    whole batch first, at B = 128, N = 40 the expansion's arrays cost a fifth more); a
    ``retry`` row found indefinite with the DDP term is run again with the term times
    each factor of ``damping`` in turn (its last 0: without it) until one is definite (a
    second pass of the whole batch cost 4 % of a 64-scenario sweep)."""
    B, N, n = A.shape[0], A.shape[1], A.shape[2]
    nz, nj = n + 2, n + 4
    F, lj, ljj = np.zeros((1, N, nz, nj)), np.empty((1, N, nj)), np.zeros((1, N, nj, nj))
    vx, vxx = np.zeros((1, nz)), np.zeros((1, nz, nz))
    out, work = _buffers(B, N, nz, nj)
    ddp = Czz.shape[0] > 0
    for b in range(B):
        _lq_parts(A, Bm, x, u, cost, b, F, lj, ljj, vx, vxx)
        _row(F, lj, ljj, vx, vxx, mu, free, Czz, 0, b, out, work, 1.0 if ddp else 0.0)
        if ddp and retry[b]:
            for factor in damping:             # the term scaled down, last 0: Gauss-Newton
                if not out[4][b]:
                    break
                out[0][b] = 0.0                # the gains of states inert only without it
                out[4][b] = False
                _row(F, lj, ljj, vx, vxx, mu, free, Czz, 0, b, out, work, factor)
    return _gains(out)


def _trajectory_cost(xs, us, b, cost):
    """:meth:`~torchdrift.control.ilqr.QuadraticCost.total` of one row's ``xs [N+1, n]``,
    ``us [N, 2]`` (``cost``: the tuple :func:`line_search` packs)."""
    Q, q, Qf, qf, R, P, x_target, u_target, u_prev, has_prev, penalty, penalty_target = cost[:12]
    N, n = us.shape[0], xs.shape[1]
    total = 0.0
    for i in range(N):
        for j in range(n):
            d = xs[i, j] - x_target[b, i, j]
            total += Q[j] * d * d + q[j] * xs[i, j]
        for p in range(2):
            d = us[i, p] - u_target[b, i, p]
            e = us[i, p] - penalty_target[b, i, p]
            total += R[p] * d * d + penalty[b, p] * e * e
            if i > 0:
                d = us[i, p] - us[i - 1, p]
                total += P[p] * d * d
            elif has_prev:
                d = us[0, p] - u_prev[b, p]
                total += P[p] * d * d
    for j in range(n):
        d = xs[N, j] - x_target[b, N, j]
        total += Qf[j] * d * d + qf[j] * xs[N, j]
    return total


def _at_least(v, floor):
    """``torch.clamp(v, min=floor)`` of a float (NaN stays NaN)."""
    return v if math.isnan(v) or v >= floor else floor


def fit_prefers(a, a_next, decrease, slope):
    """Whether the quadratic along the search line through the cost ``J`` at 0 (slope
    ``dV1``) and ``J - decrease`` at step ``a`` is higher at ``a_next`` than at ``a``:
    the line search then rolls ``a_next`` out no more (floats or tensors)."""
    curvature = (-decrease - a * slope) / (a * a)
    return a_next * slope + a_next * a_next * curvature >= -decrease


def _gains_converged(gain, previous, limit):
    """An accepted step's ``gain`` within ``limit``, or the geometric tail of the gains to
    come (their ratio to the ``previous`` one's, where that is below 1) within it."""
    rate = gain / previous
    return gain <= limit or (math.isfinite(previous) and rate < 1.0
                             and gain * rate / (1.0 - rate) <= limit)


def _candidate(x, u, k, K, a, row, base, dz, xs, us, b, cost):
    """One line-search candidate of row ``b``: ``u + a k`` tracked with ``K`` from ``x``
    (its rows ``x [N+1, n]``, ``u, k [N, 2]``, ``K``) rolled out into ``xs, us``; returns
    its cost (``base``, ``dz``: scratch)."""
    no_box = np.array([np.inf, np.inf])
    for i in range(u.shape[0]):
        for p in range(2):
            base[i, p] = u[i, p] + a * k[i, p]
    _closed_loop(x[0], x, u, base, K, -no_box, no_box, row, dz, xs, us)
    return _trajectory_cost(xs, us, b, cost)


def _extend(x, u, k, K, a, extensions, best_J, row, base, dz, xs, us, b, cost, x_out, u_out):
    """The extensions of one row's line search (``ILQRSettings.step_extensions``): the
    steps ``2 a, 4 a, ...`` rolled out in order while each improves on the last, the last
    that did into ``x_out, u_out``; returns its cost (``best_J`` where none did)."""
    for _ in range(extensions):
        a = 2.0 * a
        Jn = _candidate(x, u, k, K, a, row, base, dz, xs, us, b, cost)
        if not (math.isfinite(Jn) and Jn < best_J):
            break
        best_J = Jn
        x_out[:], u_out[:] = xs, us
    return best_J


def _line_search(x, u, J, k, K, dV1, dV2, bad, mu, delta, gain, converged, failed, near,
                 alphas, st, cost, model):
    """The kernel of :func:`line_search`: ``st = (tol, accept_ratio, mu_factor, mu_min,
    mu_max, second_order_switch, step_extensions)``; returns ``x, u, J, mu, delta, gain``
    and the three flags."""
    tol, accept, f, mu_min, mu_max, switch, extensions = st
    B, N, n = x.shape[0], u.shape[1], x.shape[2]
    x_out, u_out = x.copy(), u.copy()
    J_out, mu_out, delta_out, gain_out = J.copy(), mu.copy(), delta.copy(), gain.copy()
    conv_out, failed_out, near_out = converged.copy(), failed.copy(), near.copy()
    xs, us = np.empty((N + 1, n)), np.empty((N, 2))
    base, dz = np.empty((N, 2)), np.empty(n + 2)
    for b in range(B):
        row = model_row(model, b)
        scale = _at_least(abs(J[b]), 1e-12)
        flat = not bad[b] and abs(dV1[b] + dV2[b]) <= tol * scale
        local = near[b] or abs(dV1[b] + dV2[b]) <= switch * scale
        best, best_J = -1, np.inf
        for s in range(0 if bad[b] or flat else alphas.shape[0]):   # no step: no rollout
            a = alphas[s]
            Jn = _candidate(x[b], u[b], k[b], K[b], a, row, base, dz, xs, us, b, cost)
            expected = _at_least(-(a * dV1[b] + a * a * dV2[b]), 1e-300)
            ok = math.isfinite(Jn) and Jn < J[b] and (J[b] - Jn) / expected > accept
            if ok and Jn < best_J:
                best, best_J = s, Jn
                x_out[b], u_out[b] = xs, us
                if local and s + 1 < alphas.shape[0] and _fit_prefers(
                        a, alphas[s + 1], J[b] - Jn, dV1[b]):
                    if s == 0 and not _fit_prefers(a, 2.0 * a, J[b] - Jn, dV1[b]):
                        best_J = _extend(x[b], u[b], k[b], K[b], a, int(extensions), best_J,
                                         row, base, dz, xs, us, b, cost, x_out[b], u_out[b])
                    break                 # near a minimum the line's quadratic fit decides
            elif best >= 0:               # past the best accepted one: the rest not rolled out
                break
        any_ok = best >= 0
        if any_ok:
            J_out[b], gain_out[b] = best_J, J[b] - best_J
        done = flat or (any_ok and _gains_converged(gain_out[b], gain[b] if near[b] else np.inf,
                                                    tol * scale))
        if not flat:
            delta_out[b] = min(delta[b] / f, 1 / f) if any_ok else max(delta[b] * f, f)
            mu_out[b] = min(max(mu[b] * delta_out[b], mu_min), mu_max)
        lost = not any_ok and not done and mu_out[b] >= mu_max
        close = any_ok and J[b] - J_out[b] <= switch * abs(J_out[b])
        conv_out[b] |= done
        failed_out[b] |= lost
        near_out[b] |= close
    return x_out, u_out, J_out, mu_out, delta_out, gain_out, conv_out, failed_out, near_out


if AVAILABLE:
    _trajectory_cost = numba.njit(cache=True, error_model="numpy")(_trajectory_cost)
    _at_least = numba.njit(cache=True)(_at_least)
    _fit_prefers = numba.njit(cache=True)(fit_prefers)
    _gains_converged = numba.njit(cache=True)(_gains_converged)
    _candidate, _extend = (numba.njit(cache=True, error_model="numpy")(f)
                           for f in (_candidate, _extend))
    _line_search_kernel = numba.njit(cache=True, error_model="numpy")(_line_search)
    _lq_parts = numba.njit(cache=True)(_lq_parts)
    _lq_kernel = numba.njit(cache=True)(_lq)
    _embedding_kernel = numba.njit(cache=True, error_model="numpy")(_embedding)
else:                                                  # pragma: no cover
    _line_search_kernel = _lq_kernel = _embedding_kernel = None
