"""Batched iterative LQR with an input-rate cost (Tassa, Erez & Todorov 2012; paper Sec. II-B).

Solves, for ``B`` independent scenarios at once,

    min_u  sum_{i<N} l_i(x_i, u_i) + sum_{0<i<N} ||u_i - u_{i-1}||^2_P + l_f(x_N),
    x_{i+1} = f(x_i, u_i),

with the diagonal quadratic cost of :class:`QuadraticCost`. The smoothing term couples
consecutive inputs; it is carried exactly by the input-augmented state
``z_i = [x_i; p_i]``, ``p_i = u_{i-1}`` (``z_{i+1} = [f(x_i, u_i); u_i]``), so the Riccati
recursion runs on ``n + m`` states. Backward pass with the full Q-function expansions,
taken jointly over ``zeta = [z; u]`` with ``F = [F_z F_u]``::

    Q_zeta = l_zeta + F^T V_z     Q_zetazeta = l_zetazeta + F^T V_zz F
    [k K] = -(Q_uu + mu I)^-1 [Q_u Q_uz]
    V_z  = Q_z  + K^T Q_uu k + K^T Q_u + Q_uz^T k
    V_zz = Q_zz + K^T Q_uu K + K^T Q_uz + Q_uz^T K

(second-order dynamics terms dropped, as in iLQR), Levenberg-Marquardt ``mu`` per
scenario, and a backtracking line search whose candidate step sizes are rolled out in
parallel (an extra batch dimension). Jacobians of ``f`` come from the dynamics'
``linearize`` for the whole horizon in one call. Scenarios that converged leave the batch
when the dynamics can ``select`` scenarios (else they are frozen in place).

On CPU tensors that want no gradient the rollouts run through NumPy
(:mod:`torchdrift.dynamics.backends`: ~1-2 us per op against eager torch's ~4-6 us on
these tiny arrays) and the Riccati recursion (two inputs, ``float64``) as machine code
(:mod:`torchdrift.control.native`, numba); on a GPU, under autograd or ``torch.compile``
the same code runs in torch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from torchdrift._checks import require_positive
from torchdrift.control import native
from torchdrift.control.kernels import kernel, matmul, solve_spd
from torchdrift.control.result import Profile, SolverResult, SolverStatus, WarmStart
from torchdrift.dynamics.backends import numpy_ready, numpy_step, unbind
from torchdrift.dynamics.belief import ZeroResidual
from torchdrift.dynamics.integrators import rollout
from torchdrift.errors import ParameterError


@dataclass
class QuadraticCost:
    """Diagonal quadratic cost with per-stage targets, batch-first.

    ``l_i(x, u) = sum Q (x - x_t,i)^2 + q.x + sum R (u - u_t,i)^2 + sum R_p (u - c_i)^2``,
    ``+ sum P (u_i - u_{i-1})^2`` for ``i >= 1``, and
    ``l_f(x) = sum Q_f (x - x_t,N)^2 + q_f.x``.

    Attributes:
        Q, q, Qf, qf: ``[n]`` state weights (quadratic, linear; stage and terminal).
        x_target: ``[B, N+1, n]`` state targets (stage ``N``: the terminal one).
        R: ``[m]`` input weight; ``u_target``: ``[B, N, m]`` input targets.
        P: Optional ``[m]`` weight on input increments (the smoothing term).
        u_prev: Optional ``[B, m]`` input applied before stage 0: with it the smoothing term
            also weighs ``u_0 - u_prev``.
        penalty: Optional ``[m]`` or per-scenario ``[B, 1, m]`` extra input weight toward
            ``penalty_target [B, N, m]`` (the ADMM augmented-Lagrangian term).
    """

    Q: torch.Tensor
    q: torch.Tensor
    Qf: torch.Tensor
    qf: torch.Tensor
    x_target: torch.Tensor
    R: torch.Tensor
    u_target: torch.Tensor
    P: torch.Tensor | None = None
    u_prev: torch.Tensor | None = None
    penalty: torch.Tensor | None = None
    penalty_target: torch.Tensor | None = None

    def _extra(self, x):
        return (slice(None),) + (None,) * (x.ndim - self.x_target.ndim)

    def total(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Cost ``[B, *S]`` of ``x [B, *S, N+1, n]``, ``u [B, *S, N, m]`` (``S``: candidates)."""
        e = self._extra(x)
        dx = x - self.x_target[e]
        stage = (self.Q * dx[..., :-1, :] ** 2 + self.q * x[..., :-1, :]).sum((-1, -2))
        term = (self.Qf * dx[..., -1, :] ** 2 + self.qf * x[..., -1, :]).sum(-1)
        effort = (self.R * (u - self.u_target[e]) ** 2).sum((-1, -2))
        if self.P is not None:
            effort = effort + (self.P * u.diff(dim=-2) ** 2).sum((-1, -2))
            if self.u_prev is not None:
                effort = effort + (self.P * (u[..., 0, :] - self.u_prev[e]) ** 2).sum(-1)
        if self.penalty is not None:
            pen = self.penalty[e] if self.penalty.ndim == 3 else self.penalty
            effort = effort + (pen * (u - self.penalty_target[e]) ** 2).sum((-1, -2))
        return stage + term + effort

    def select(self, index: torch.Tensor) -> QuadraticCost:
        """The cost of the scenarios ``index``."""
        pick = lambda t: t[index] if t is not None and t.ndim == 3 else t  # noqa: E731
        return replace(self, x_target=self.x_target[index], u_target=self.u_target[index],
                       u_prev=None if self.u_prev is None else self.u_prev[index],
                       penalty=pick(self.penalty), penalty_target=pick(self.penalty_target))

    def expansion(self, x: torch.Tensor, u: torch.Tensor):
        """Derivatives on ``zeta = [x; p; u]`` over the horizon, ``p_i = u_{i-1}``.

        Returns:
            ``l_zeta [B, N, n+2m]``, ``l_zetazeta [B, N, n+2m, n+2m]`` and the terminal
            ``V_z [B, n+m]``, ``V_zz [B, n+m, n+m]``.
        """
        B, N, m = u.shape
        n = x.shape[-1]
        lx = 2 * self.Q * (x[:, :-1] - self.x_target[:, :-1]) + self.q
        lu = 2 * self.R * (u - self.u_target)
        luu = (2 * self.R).expand(B, N, m)
        if self.penalty is not None:
            lu = lu + 2 * self.penalty * (u - self.penalty_target)
            luu = luu + 2 * self.penalty
        P = torch.zeros_like(lu) if self.P is None else self.P.expand(B, N, m).clone()
        if self.u_prev is None:
            P[:, 0] = 0.0                                      # no u_{-1} in the OCP
        u_before = u[:, :1] if self.u_prev is None else self.u_prev[:, None]
        du = torch.cat((u[:, :1] - u_before, u.diff(dim=1)), 1)
        lp = -2 * P * du
        lj = torch.cat((lx, lp, lu + 2 * P * du), -1)
        diag = torch.cat((2 * self.Q.expand(B, N, n), 2 * P, luu + 2 * P), -1)
        ljj = torch.diag_embed(diag)
        cross = torch.diag_embed(-2 * P)
        ljj[..., n:n + m, n + m:] = cross
        ljj[..., n + m:, n:n + m] = cross
        vx = torch.cat((2 * self.Qf * (x[:, -1] - self.x_target[:, -1]) + self.qf,
                        u.new_zeros(B, m)), -1)
        vxx = torch.diag_embed(torch.cat((2 * self.Qf.expand(B, n), u.new_zeros(B, m)), -1))
        return lj, ljj, vx, vxx


@dataclass(frozen=True)
class ILQRSettings:
    """iLQR settings.

    Attributes:
        max_iterations: Iteration limit.
        tol: Relative cost-decrease tolerance for convergence.
        mu_init, mu_min, mu_max, mu_factor: Levenberg-Marquardt schedule on ``Q_uu``
            (Tassa et al. 2012: the factor itself grows by ``mu_factor`` while steps fail
            and shrinks while they succeed, so a run of failures escalates quickly).
        step_sizes: Line-search candidates, in the order they are tried: the search takes
            the cheapest accepted one up to the first that does not improve on an accepted
            one, or, near a minimum (the DDP phase, or a step predicted to gain at most
            ``second_order_switch`` of the cost), up to an improving one where
            the quadratic through the cost, its slope ``dV1`` and that candidate's cost is
            higher at the next candidate (the compiled search rolls no more out: the same
            choice where the cost is unimodal, or quadratic, along the candidates; far
            from a minimum it is not: a binding-box step's full step fit the quadratic
            model to 1 % and 0.8 still gained a third more).
        step_extensions: Near a minimum, where the first candidate was accepted and the
            line's quadratic fit (through the cost, ``dV1`` and that candidate's cost) is
            lower at twice its step: up to this many doublings of it rolled out in order,
            while each improves on the last (0: none). The curvature that capped the step
            may be one the cost lacks (the Gauss-Newton one where DDP's ``Q_uu`` is
            indefinite): measured, a row that crept 26 iterations at 1.4e-7 of its cost
            each, the cost falling on linearly to 64 x the step; on the benchmark's
            warm-started B = 256 GP steps -5 % row-iterations, the longest row's 77 -> 52.
        accept_ratio: Minimal actual/expected decrease for a step to be accepted.
        second_order: Keep the dynamics' second derivatives in the backward pass (DDP, with
            the costates of the previous pass) where the dynamics offer
            ``weighted_hessian``; iLQR's Gauss-Newton model converges only linearly where
            the model is strongly curved (the GP residual).
        ddp_damping: Where the DDP term makes a scenario's ``Q_uu`` indefinite, its pass is
            run again with the term times these factors in turn, then without it
            (Gauss-Newton), the first definite one taken. Gauss-Newton's curvature, which
            the cost may not have, capped such rows' steps (measured on the benchmark's
            B = 256 GP sequence: a row zig-zagged 22 iterations; with (0.5, 0.25) the
            longest one-row run 22 -> 9 iterations, a step's row-iterations -3 %, its time
            -20 %). ``()``: Gauss-Newton at once.
        second_order_switch: Relative cost decrease of an accepted step below which a
            scenario switches from Gauss-Newton to second order (and stays there); a
            solve from the shifted plan of a converged one starts there
            (:meth:`ILQR.solve`'s ``second_order``; measured on the benchmark's
            warm-started B = 256 GP steps: Gauss-Newton's first steps overshot, 3.3
            line-search rollouts a row against 1.1 in the second-order phase; starting
            there 12 % fewer iterations, a fifth less time). A cold start, or a solve
            continued from one stopped unconverged, begins with Gauss-Newton, which keeps
            to the basin of its initial guess.
        compile: Run the rollouts, the line search, the linearization and the LQ backward
            pass as ``torch.compile`` kernels (:mod:`torchdrift.control.kernels`: a one-off
            compile of minutes, cached on disk; then ~5 x faster MPC steps; eager where
            compiling fails).
    """

    max_iterations: int = 50
    tol: float = 1e-9
    mu_init: float = 1e-6
    mu_min: float = 1e-9
    mu_max: float = 1e10
    mu_factor: float = 10.0
    step_sizes: tuple[float, ...] = field(default=(1.0, 0.8, 0.6, 0.4, 0.2, 0.05))
    step_extensions: int = 6
    accept_ratio: float = 1e-4
    second_order: bool = True
    ddp_damping: tuple[float, ...] = field(default=(0.5, 0.25))
    second_order_switch: float = 1e-3
    compile: bool = False

    def __post_init__(self):
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ParameterError(f"ILQRSettings.max_iterations must be an int >= 1, "
                                 f"got {self.max_iterations!r}")
        for name in ("tol", "mu_init", "mu_min", "mu_max", "mu_factor"):
            require_positive(f"ILQRSettings.{name}", getattr(self, name))
        if not self.mu_factor > 1 or not self.mu_min <= self.mu_init <= self.mu_max:
            raise ParameterError("ILQRSettings needs mu_factor > 1 and mu_min <= mu_init "
                                 "<= mu_max")
        if not self.step_sizes or not all(0 < a <= 1 for a in self.step_sizes):
            raise ParameterError(f"ILQRSettings.step_sizes must be in (0, 1], "
                                 f"got {self.step_sizes!r}")
        if not all(0 < f < 1 for f in self.ddp_damping):
            raise ParameterError(f"ILQRSettings.ddp_damping must be factors in (0, 1), "
                                 f"got {self.ddp_damping!r}")
        if not (isinstance(self.step_extensions, int) and self.step_extensions >= 0):
            raise ParameterError(f"ILQRSettings.step_extensions must be an int >= 0, "
                                 f"got {self.step_extensions!r}")


def augment(A: torch.Tensor, Bm: torch.Tensor) -> torch.Tensor:
    """``F = [F_z F_u] [B, N, n+m, n+2m]`` of the input-augmented state ``z = [x; u_prev]``."""
    n, m = Bm.shape[-2:]
    F = A.new_zeros(*A.shape[:-2], n + m, n + 2 * m)
    F[..., :n, :n] = A
    F[..., :n, n + m:] = Bm
    F[..., n:, n + m:] = torch.eye(m, dtype=A.dtype, device=A.device)
    return F


def riccati(F: torch.Tensor, lj, ljj, vx, vxx, mu: torch.Tensor,
            free: torch.Tensor | None = None, Czz: torch.Tensor | None = None):
    """The backward pass on the augmented system.

    Args:
        F: ``[B, N, nz, nz+m]`` augmented Jacobians (:func:`augment`).
        lj, ljj, vx, vxx: :meth:`QuadraticCost.expansion`.
        mu: ``[B]`` Levenberg-Marquardt regularization.
        free: Optional ``[B, N, m]`` 0/1 mask of the inputs that may move; the others are
            held (their rows of ``k`` and ``K`` are zero): the Newton step of the inputs
            ``F`` is then ``-(F Q_uu F + (I - F))^-1 F [Q_u Q_uz]``.
        Czz: Optional ``[B, N, nj, nj]`` second-order term ``V_x'^T f_zetazeta`` in ``zeta``
            (:func:`embed_hessian`), added to ``Q_zetazeta`` (DDP, with the costates ``V_x'``
            of an earlier pass).

    Returns:
        ``k [B, N, m]``, ``K [B, N, m, nz]``, expected-decrease terms ``dV1, dV2 [B]``,
        a per-scenario flag of a non-positive-definite ``Q_uu + mu I``, ``Q_u [B, N, m]``
        (the cost-to-go gradient with respect to each input) and the costates
        ``[B, N, n]`` (``V_x`` of the state after each stage).
    """
    args, m = (F, lj, ljj, vx, vxx, mu, free, Czz), F.shape[-1] - F.shape[-2]
    if m == 2 and numpy_ready(*args):                               # the closed-form solve
        arrays = [None if a is None else a.numpy() for a in args]
        out = None
        if native.AVAILABLE and all(a is None or a.dtype == np.float64 for a in arrays):
            out = native.riccati_two_inputs(*arrays)                # compiled (numba)
        if out is None:
            out = _riccati(*arrays, np, _solve_spd_2x2, np.eye(2, dtype=arrays[0].dtype))
        return tuple(torch.from_numpy(np.ascontiguousarray(o)) for o in out)
    return _riccati(*args, torch, solve_spd, torch.eye(m, dtype=F.dtype, device=F.device))


def _riccati(F, lj, ljj, vx, vxx, mu, free, Czz, xp, solve, eye):
    """:func:`riccati` in the array namespace ``xp`` (``torch`` or NumPy): ``solve`` its
    ``(M, H) -> (M^-1 H, not-positive-definite flag)``, ``eye`` its ``[m, m]`` identity."""
    N, nz, nj = F.shape[1:]
    m = nj - nz
    reg = mu[:, None, None] * eye
    T = lambda a: a.swapaxes(-1, -2)  # noqa: E731
    Vx, Vxx = vx[..., None], vxx
    Fs, ljs, ljjs = unbind(F, 1), unbind(lj[..., None], 1), unbind(ljj, 1)
    Fts = [T(f) for f in Fs]
    if free is not None:                # F (Q_uu + mu I) F + (I - F) and F [Q_u Q_uz] per stage
        frees = unbind(free[..., None], 1)
        pairs = unbind(free[..., None] * free[..., None, :], 1)
        holds = unbind((1 - free)[..., None] * eye, 1)
    Czzs = None if Czz is None else unbind(Czz, 1)
    n = nz - m
    gains, Qus, Quus, infos, costates = ([None] * N for _ in range(5))
    for i in reversed(range(N)):
        Qj = ljs[i] + matmul(Fts[i], Vx)                           # [B, nj, 1]
        Qjj = ljjs[i] + matmul(Fts[i], matmul(Vxx, Fs[i]))         # [B, nj, nj]
        if Czzs is not None:
            Qjj = Qjj + Czzs[i]
        costates[i] = Vx[:, :n, 0]
        Qu, Quz, Quu = Qj[:, nz:], Qjj[:, nz:, :nz], Qjj[:, nz:, nz:]
        H = xp.concat((Qu, Quz), -1)                               # [B, m, 1+nz]
        if free is None:
            G, infos[i] = solve(Quu + reg, H)                      # -[k K]
        else:
            G, infos[i] = solve((Quu + reg) * pairs[i] + holds[i], frees[i] * H)
        G = -G
        # V = Q_z + K^T (Q_uu [k K] + [Q_u Q_uz]) + Q_uz^T [k K]  (full updates)
        W = matmul(T(G[..., 1:]), matmul(Quu, G) + H) + matmul(T(Quz), G)
        Vx = Qj[:, :nz] + W[..., :1]
        Vxx = Qjj[:, :nz, :nz] + W[..., 1:]
        Vxx = 0.5 * (Vxx + T(Vxx))
        gains[i], Qus[i], Quus[i] = G, Qu, Quu
    G = xp.nan_to_num(xp.stack(gains, 1))                          # [B, N, m, 1+nz]
    k, K = G[..., 0], G[..., 1:]
    Qu, Quu = xp.stack(Qus, 1)[..., 0], xp.stack(Quus, 1)
    dV1 = (k * Qu).sum((-1, -2))
    dV2 = 0.5 * (k * (Quu @ k[..., None])[..., 0]).sum((-1, -2))
    bad = (xp.stack(infos, 1) > 0).any(1)
    return k, K, dV1, dV2, bad, Qu, xp.stack(costates, 1)


def _solve_spd_2x2(M: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~torchdrift.control.kernels.solve_spd` of ``M [B, 2, 2]`` in NumPy: the closed
    form ``[[d, -b], [-b, a]] / (a d - b^2)`` (as the compiled kernels solve it)."""
    a, b, d = M[:, 0, 0], M[:, 0, 1], M[:, 1, 1]
    det = a * d - b * b
    inv = np.empty_like(M)                        # assigned: np.stack costs ~8 us a call
    inv[:, 0, 0], inv[:, 1, 1], inv[:, 0, 1], inv[:, 1, 0] = d, a, -b, -b
    return (inv / det[:, None, None]) @ H, ((a <= 0) | (det <= 0)).astype(np.int32)


def lq_backward(A: torch.Tensor, Bm: torch.Tensor, cost: QuadraticCost, x: torch.Tensor,
                u: torch.Tensor, mu: torch.Tensor, free: torch.Tensor | None = None,
                Czz: torch.Tensor | None = None, retry: torch.Tensor | None = None,
                damping: tuple[float, ...] = ()):
    """:func:`riccati` of the Jacobians ``A [B, N, n, n]``, ``B [B, N, n, m]`` and the
    expansion of ``cost`` along ``x [B, N+1, n]``, ``u [B, N, m]`` (one compiled call where
    :func:`~torchdrift.control.native.lq_backward` applies); the scenarios of ``retry [B]``
    (bool) whose ``Q_uu`` the DDP term ``Czz`` makes indefinite are solved again with the
    term times each factor of ``damping`` in turn, then without it
    (:func:`_lq_pass_where_definite`; compiled: those rows alone, in the same call)."""
    fused = native.lq_backward(A, Bm, cost, x, u, mu, free, Czz, retry, damping)
    if fused is not None:
        return tuple(torch.from_numpy(o) for o in fused)
    expansion = cost.expansion(x, u)
    if retry is None:
        return riccati(augment(A, Bm), *expansion, mu, free, Czz)
    return _lq_pass_where_definite(
        lambda ddp_term: riccati(augment(A, Bm), *expansion, mu, free, ddp_term), Czz, retry,
        damping)


def embed_hessian(H: torch.Tensor, m: int) -> torch.Tensor:
    """``[B, N, n+m, n+m]`` in ``[x; u]`` -> ``[B, N, nj, nj]`` in ``zeta = [x; p; u]``."""
    n = H.shape[-1] - m
    idx = torch.cat((torch.arange(n), torch.arange(n + m, n + 2 * m))).to(H.device)
    out = H.new_zeros(*H.shape[:-2], n + 2 * m, n + 2 * m)
    out[..., idx[:, None], idx] = H
    return out


def closed_loop_rollout(step, x0: torch.Tensor, x: torch.Tensor, u: torch.Tensor,
                        u_base: torch.Tensor, K: torch.Tensor, box=None):
    """Roll out ``u_i = u_base_i + K_i [x_i' - x_i; u_{i-1}' - u_{i-1}]`` from ``x0``.

    Compiled where the dynamics have a compiled twin (:mod:`torchdrift.control.native`),
    else in NumPy where the dynamics' ``numpy_step`` applies, else in torch.

    Args:
        step: Dynamics ``step(x, u)``.
        x0: ``[B, *S, n]`` start.
        x, u: ``[B, N+1, n]``, ``[B, N, m]`` nominal trajectory the gains act around.
        u_base: ``[B, *S, N, m]`` feed-forward controls.
        K: ``[B, N, m, n+m]`` gains.
        box: Optional :class:`~torchdrift.control.ocp.InputBox` each control is projected
            onto.

    Returns:
        ``x' [B, *S, N+1, n]``, ``u' [B, *S, N, m]``.
    """
    compiled = native.closed_loop_rollout(step, x0, x, u, u_base, K, box)
    if compiled is not None:
        return compiled
    clamp = None if box is None else box.clamp
    step_numpy = numpy_step(step, x0, x, u, u_base, K)
    if step_numpy is not None:
        arrays = (a.numpy() for a in (x0, x, u, u_base, K))
        return tuple(torch.from_numpy(a) for a in _closed_loop_rollout(step_numpy, *arrays,
                                                                       clamp, np))
    return _closed_loop_rollout(step, x0, x, u, u_base, K, clamp, torch)


def _closed_loop_rollout(step, x0, x, u, u_base, K, clamp, xp):
    """:func:`closed_loop_rollout` in the array namespace ``xp`` (``torch`` or NumPy);
    ``clamp``: the box's projection (``InputBox.clamp``) or ``None``."""
    extra = (slice(None),) + (None,) * (x0.ndim - 2)
    xs, us = [x0], []
    x_ref, u_ref = unbind(x[extra], -2), unbind(u[extra], -2)
    bases, Ks = unbind(u_base, -2), unbind(K[extra], -3)
    du = xp.zeros_like(bases[0])
    for i, base in enumerate(bases):
        dz = xp.concat((xs[-1] - x_ref[i], du), -1)[..., None]
        ui = base + matmul(Ks[i], dz)[..., 0]
        if clamp is not None:
            ui = clamp(ui)
        du = ui - u_ref[i]
        us.append(ui)
        xs.append(step(xs[-1], ui))
    return xp.stack(xs, -2), xp.stack(us, -2)


def linearize(dynamics, x: torch.Tensor, u: torch.Tensor,
              second_order: torch.Tensor | None = None, costates: torch.Tensor | None = None):
    """Jacobians along ``x [B, N+1, n]``, ``u [B, N, m]`` and the DDP term.

    Returns:
        ``A [B, N, n, n]``, ``B [B, N, n, m]`` and, for the scenarios flagged in
        ``second_order [B]`` (where the dynamics offer ``weighted_hessian``; both from one
        set of jets where they offer ``linearize_with_hessian``), ``Czz``
        (:func:`embed_hessian` of the Hessians weighted by ``costates [B, N, n]``; zero for
        the other scenarios; a float ``second_order`` scales each scenario's term), else
        ``None``.
    """
    weighted = getattr(dynamics, "weighted_hessian", None)
    if second_order is None or weighted is None:
        return (*dynamics.linearize(x[:, :-1], u), None)
    # the unflagged scenarios' second derivatives weighed out (not computed where can be)
    costates = costates * second_order.to(costates).reshape(-1, 1, 1)
    flagged = second_order != 0                       # (a scale is in the weights already)
    both = getattr(dynamics, "linearize_with_hessian", None)    # one set of jets for both
    if both is not None:
        A, Bm, H = both(x[:, :-1], u, costates)
    else:
        A, Bm = dynamics.linearize(x[:, :-1], u)
        H = weighted(x[:, :-1], u, costates)
    Czz = native.masked_embedding(H, u.shape[-1], flagged)
    if Czz is None:
        Czz = embed_hessian(H, u.shape[-1])
        Czz = Czz * flagged.to(Czz).reshape(-1, 1, 1, 1)
    return A, Bm, Czz


def backward_pass(dynamics, cost: QuadraticCost, x, u, mu, free, second_order, costates):
    """:func:`linearize` and :func:`lq_backward` in one (one kernel when compiled: a call
    less per iteration, and the Jacobians never leave the fused loops; used for dynamics
    without a learned residual, where it pays)."""
    A, Bm, Czz = linearize(dynamics, x, u, second_order, costates)
    return lq_backward(A, Bm, cost, x, u, mu, free, _zero_hessian(A, u) if Czz is None else Czz)


def _zero_hessian(A: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """The DDP term ``Czz [B, N, n+2m, n+2m]`` of no second order (zeros)."""
    nj = A.shape[-1] + 2 * u.shape[-1]
    return A.new_zeros(*A.shape[:-2], nj, nj)


def _lq_pass_where_definite(lq_pass, Czz: torch.Tensor, flagged: torch.Tensor,
                            damping: tuple[float, ...] = ()):
    """``lq_pass(Czz)`` through :func:`_damped_where_indefinite`: ``Czz`` carries the DDP
    terms of the ``flagged [B]`` scenarios; the later passes scale down (and at last drop)
    the terms of those found indefinite."""
    return _damped_where_indefinite(
        lambda ddp: lq_pass(Czz if ddp is flagged else Czz * ddp.to(Czz).reshape(-1, 1, 1, 1)),
        flagged, damping)


def _damped_where_indefinite(backward, second_order: torch.Tensor,
                             damping: tuple[float, ...] = ()):
    """``backward(second_order [B])`` (a pass with the DDP term of the flagged scenarios),
    run again for the scenarios whose ``Q_uu`` it found indefinite with their term times
    each factor of ``damping`` in turn (``backward`` of a ``[B]`` float scale), then
    without it (Gauss-Newton), until their pass is definite."""
    out = backward(second_order)
    indefinite = out[4] & second_order
    scale = second_order.to(out[0].dtype)
    for factor in (*damping, 0.0):
        if not bool(indefinite.any()):
            break
        scale = torch.where(indefinite, factor, scale)
        out = backward(scale)
        indefinite = out[4] & indefinite
    return out


def total_cost(cost: QuadraticCost, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """:meth:`QuadraticCost.total` as a function (a kernel when compiled)."""
    return cost.total(x, u)


def line_search_candidates(step, cost: QuadraticCost, x: torch.Tensor, u: torch.Tensor,
                           k: torch.Tensor, K: torch.Tensor, alphas: torch.Tensor):
    """The iterates ``u + alpha k`` (tracked with ``K``) for every step size at once.

    Args:
        step: Dynamics ``step(x, u)``.
        x, u: ``[B, N+1, n]``, ``[B, N, m]`` current trajectory.
        k, K: ``[B, N, m]``, ``[B, N, m, n+m]`` from :func:`riccati`.
        alphas: ``[S]`` step sizes.

    Returns:
        ``x' [B, S, N+1, n]``, ``u' [B, S, N, m]`` and their costs ``[B, S]``.
    """
    base = u[:, None] + alphas[:, None, None] * k[:, None]                 # [B, S, N, m]
    xn, un = closed_loop_rollout(step, x[:, None, 0].expand(-1, len(alphas), -1), x, u,
                                 base, K)
    return xn, un, cost.total(xn, un)


def predicts_no_decrease(dV1: torch.Tensor, dV2: torch.Tensor, bad: torch.Tensor,
                         J: torch.Tensor, tol: float) -> torch.Tensor:
    """``[B]`` scenarios converged by the backward pass alone: ``Q_uu`` positive definite and
    the full step's predicted decrease ``|dV1 + dV2|`` within ``tol`` of the cost ``J``
    (the iterate is kept: no step is taken, the LM schedule is left as it is)."""
    return ~bad & ((dV1 + dV2).abs() <= tol * J.abs().clamp(min=1e-12))


def line_search(step, cost: QuadraticCost, settings: ILQRSettings, x, u, J, k, K, dV1, dV2,
                bad, mu, delta, gain, flags):
    """The line search of one iteration and its bookkeeping (one kernel when compiled).

    Rolls out every candidate of ``settings.step_sizes`` (:func:`line_search_candidates`),
    takes the cheapest accepted one before the first that does not improve on an accepted
    one or after one the line's quadratic fit prefers (see :class:`ILQRSettings`), tests
    convergence and updates the LM schedule. Converged: no decrease predicted, an accepted
    step that gains at most ``tol |J|``, or a second-order one whose gain ``g`` over the
    previous one's (ratio ``rho < 1``) puts the geometric tail ``g rho / (1 - rho)`` of the
    gains to come within ``tol |J|`` (saves the last, confirming iteration of a converging
    row; not after Gauss-Newton steps, whose rate varies: measured 0.85, 0.04, 4e-4 on one
    row, whose next gain was 30 x that tail).

    Args:
        x, u, J: ``[B, N+1, n]``, ``[B, N, m]``, ``[B]`` current iterate and its cost.
        k, K, dV1, dV2, bad: from :func:`riccati` (``bad [B]``: ``Q_uu`` not positive
            definite).
        mu, delta: ``[B]`` LM regularization and its factor.
        gain: ``[B]`` the cost decrease of the last accepted step (``inf`` before one).
        flags: ``[B]`` bool ``(converged, failed, near)`` of the iterations so far.

    Returns:
        ``x, u, J, mu, delta, gain`` updated (unchanged where no step was accepted), the
        ``flags``
        with this iteration's or-ed in (``near``: a step gained little, switch to DDP) and
        ``active [B]`` (neither converged nor failed).
    """
    st = settings
    alphas = torch.tensor(st.step_sizes, dtype=x.dtype, device=x.device)
    xn, un, Jn = line_search_candidates(step, cost, x, u, k, K, alphas)
    expected = -(alphas * dV1[:, None] + alphas**2 * dV2[:, None])
    ratio = (J[:, None] - Jn) / expected.clamp(min=1e-300)
    # Converged without a step where the model predicts no decrease (see
    # predicts_no_decrease); else where the accepted step gained nothing.
    flat = predicts_no_decrease(dV1, dV2, bad, J, st.tol)
    ok = (torch.isfinite(Jn) & (Jn < J[:, None]) & (ratio > st.accept_ratio)
          & ~(bad | flat)[:, None])
    any_ok = ok.any(1)
    # in order, up to the first candidate that does not improve on an accepted one (the
    # compiled line search rolls no more out); the cheapest accepted one up to there
    accepted = torch.where(ok, Jn, torch.full_like(Jn, float("inf")))
    best_before = torch.cat((torch.full_like(Jn[:, :1], float("inf")),
                             accepted.cummin(1).values[:, :-1]), 1)
    improves = accepted < best_before
    # also past, near a minimum (DDP, or a small predicted step): those after an improving
    # one whose quadratic fit prefers it to the next
    local = flags[2] | ((dV1 + dV2).abs() <= st.second_order_switch * J.abs().clamp(min=1e-12))
    fit_stop = (improves[:, :-1] & local[:, None]
                & native.fit_prefers(alphas[:-1], alphas[1:], J[:, None] - Jn[:, :-1],
                                     dV1[:, None]))
    past = ((torch.isfinite(best_before) & ~improves)
            | torch.cat((torch.zeros_like(fit_stop[:, :1]), fit_stop), 1))
    sel = torch.where(past.cumsum(1) > 0, torch.full_like(accepted, float("inf")),
                      accepted).argmin(1)
    rows = torch.arange(x.shape[0], device=x.device)
    x_new, u_new, J_new = xn[rows, sel], un[rows, sel], Jn[rows, sel]
    if st.step_extensions and len(alphas) > 1:
        x_new, u_new, J_new = _extended(step, cost, st, x, u, J, k, K, dV1, alphas, Jn,
                                        fit_stop[:, 0], x_new, u_new, J_new)
    gain_new = J - J_new
    previous = torch.where(flags[2], gain, torch.full_like(gain, torch.inf))   # DDP steps
    rate = gain_new / previous
    tail = torch.where(torch.isfinite(previous) & (rate < 1), gain_new * rate / (1 - rate),
                       torch.full_like(rate, torch.inf))
    converged = flat | (any_ok & (torch.minimum(gain_new, tail)
                                  <= st.tol * J.abs().clamp(min=1e-12)))
    gain = torch.where(any_ok, gain_new, gain)
    x = torch.where(any_ok[:, None, None], x_new, x)
    u = torch.where(any_ok[:, None, None], u_new, u)
    J_prev, J = J, torch.where(any_ok, J_new, J)
    f = st.mu_factor
    delta = torch.where(flat, delta, torch.where(any_ok, torch.clamp(delta / f, max=1 / f),
                                                 torch.clamp(delta * f, min=f)))
    mu = torch.where(flat, mu, (mu * delta).clamp(st.mu_min, st.mu_max))
    failed = ~any_ok & ~converged & (mu >= st.mu_max)
    # Near a minimum (a step gained little) the Newton model of DDP converges fast; far
    # from it Gauss-Newton keeps to the basin of the warm start (measured: DDP from the
    # start fell into a far worse minimum on a drift OCP whose box binds).
    near = any_ok & (J_prev - J <= st.second_order_switch * J.abs())
    converged, failed, near = flags[0] | converged, flags[1] | failed, flags[2] | near
    return x, u, J, mu, delta, gain, (converged, failed, near), ~(converged | failed)


def _extended(step, cost, st: ILQRSettings, x, u, J, k, K, dV1, alphas, Jn, stopped, x_new,
              u_new, J_new):
    """:func:`line_search`'s iterate after its extensions (``ILQRSettings.step_
    extensions``): where the fit ``stopped [B]`` the search at the first candidate and is
    lower at twice its step, the doublings ``2 a, 4 a, ...`` in order while each improves
    on the last, the last that did."""
    a = alphas[0]
    wanted = stopped & ~native.fit_prefers(a, 2 * a, J - Jn[:, 0], dV1)
    if not torch.compiler.is_compiling() and not bool(wanted.any()):
        return x_new, u_new, J_new
    longer = a * 2.0 ** torch.arange(1, st.step_extensions + 1, dtype=x.dtype,
                                     device=x.device)
    xe, ue, Je = line_search_candidates(step, cost, x, u, k, K, longer)
    before = torch.cat((Jn[:, :1], Je[:, :-1]), 1)
    taken = (wanted[:, None] & torch.isfinite(Je) & (Je < before)).long().cumprod(1)
    count = taken.sum(1)                                   # doublings taken, in order
    rows = torch.arange(x.shape[0], device=x.device)
    last = (count - 1).clamp(min=0)
    on = count > 0
    return (torch.where(on[:, None, None], xe[rows, last], x_new),
            torch.where(on[:, None, None], ue[rows, last], u_new),
            torch.where(on, Je[rows, last], J_new))


class SubBatch:
    """The dynamics of the scenarios still being solved (converged ones leave the batch).

    Re-selects only when the set changes; where the dynamics cannot select scenarios the
    whole batch stays (``index`` is then every scenario and the caller freezes the rest).
    """

    def __init__(self, dynamics, size: int):
        self.full, self.size = dynamics, size
        self.index: torch.Tensor | None = None
        self._dyn = dynamics

    def dynamics(self, index: torch.Tensor):
        """The dynamics of ``index`` (afterwards ``self.index`` says which scenarios)."""
        if self.index is not None and torch.equal(self.index, index):
            return self._dyn
        select = getattr(self.full, "select", None)
        sub = None if len(index) == self.size or select is None else select(index)
        if sub is None:
            index, sub = torch.arange(self.size, device=index.device), self.full
        self.index, self._dyn = index, sub
        return sub


class ILQR:
    """Batched iLQR on a dynamics object with ``step(x, u)`` and ``linearize(x, u)``.

    Args:
        dynamics: ``step(x [B,*,n], u [B,*,m]) -> [B,*,n]`` and
            ``linearize(x [B,N,n], u [B,N,m]) -> (A [B,N,n,n], B [B,N,n,m])``; optionally
            ``select(index)`` (the dynamics of some scenarios, or ``None``).
        settings: :class:`ILQRSettings`.
    """

    def __init__(self, dynamics, settings: ILQRSettings | None = None):
        self.dynamics = dynamics
        self.settings = settings or ILQRSettings()
        compile = self.settings.compile
        self._lq_backward = kernel(lq_backward, compile)
        self.linearize = kernel(linearize, compile)
        self._backward_pass = kernel(backward_pass, compile)
        self.rollout = kernel(rollout, compile)
        self.closed_loop_rollout = kernel(closed_loop_rollout, compile)
        self._line_search = kernel(line_search, compile)
        self.total = kernel(total_cost, compile)

    def backward(self, dynamics, cost: QuadraticCost, x, u, mu, profile: Profile, free=None,
                 second_order=None, costates=None):
        """Linearize along ``(x, u)`` and run :func:`riccati`; for the scenarios flagged in
        ``second_order [B]`` with the dynamics' ``weighted_hessian`` (if it offers one) of
        the ``costates [B, N, n]`` of the previous pass.

        Where that second-order ``Q_uu`` is indefinite (a curved residual far from its
        minimum), the scenario's step is the Gauss-Newton one of the same iterate instead
        (positive definite): an iteration that only raised ``mu`` wasted a line search,
        and the raised ``mu`` then shortened the next steps (measured on a GP step that
        crept over 170 iterations, alternating indefinite and tiny steps).
        """
        if self.settings.compile:       # one graph per kernel: always the DDP flags, a mask
            if second_order is None:
                second_order = torch.zeros(u.shape[0], dtype=torch.bool, device=u.device)
            free = torch.ones_like(u) if free is None else free
            # One kernel for both where the dynamics carry no learned residual (measured,
            # alternating in one process: nominal step -11 %, with a 50-point GP +11 %).
            residual = getattr(dynamics, "residual", None)
            if residual is None or isinstance(residual, ZeroResidual):
                with profile("backward"):   # the linearization included
                    return _damped_where_indefinite(
                        lambda ddp: self._backward_pass(dynamics, cost, x, u, mu, free, ddp,
                                                        costates), second_order,
                        self.settings.ddp_damping)
        elif second_order is not None and not bool(second_order.any()):
            second_order = None
        with profile("linearize"):
            A, Bm, Czz = self.linearize(dynamics, x, u, second_order, costates)
        with profile("backward"):
            if Czz is None:
                return self.lq_backward(A, Bm, cost, x, u, mu, free)
            # Czz carries the flagged scenarios' term already
            return self.lq_backward(A, Bm, cost, x, u, mu, free, Czz, retry=second_order)

    def lq_backward(self, A, Bm, cost: QuadraticCost, x, u, mu, free=None, Czz=None,
                    retry=None):
        """:func:`lq_backward`; compiled, every call has a mask and a second-order term
        (ones, zeros), so that one graph serves every call (and a ``retry`` is a second
        call, outside the graph)."""
        damping = self.settings.ddp_damping
        if self.settings.compile:
            free = torch.ones_like(u) if free is None else free
            Czz = _zero_hessian(A, u) if Czz is None else Czz
            if retry is not None:
                return _lq_pass_where_definite(
                    lambda ddp_term: self._lq_backward(A, Bm, cost, x, u, mu, free, ddp_term),
                    Czz, retry, damping)
        return self._lq_backward(A, Bm, cost, x, u, mu, free, Czz, retry, damping)

    def _iterate(self, dynamics, cost, x, u, J, mu, delta, gain, profile, free, flags,
                 costates):
        """One iteration for the scenarios in the batch; returns the new iterate, the
        ``flags = (converged, failed, near)`` updated and the ``active`` mask."""
        k, K, dV1, dV2, bad, grad, costates = self.backward(
            dynamics, cost, x, u, mu, profile, free,
            flags[2] if self.settings.second_order else None, costates)
        if bool(predicts_no_decrease(dV1, dV2, bad, J, self.settings.tol).all()):
            converged = torch.ones_like(flags[0])        # all converged: nothing to roll out
            return (x, u, J, mu, delta, gain, K, grad, (converged, flags[1], flags[2]),
                    torch.zeros_like(converged), costates)
        with profile("rollout"):
            args = (dynamics.step, cost, self.settings, x, u, J, k, K, dV1, dV2, bad, mu,
                    delta, gain, flags)
            compiled = None if self.settings.compile else native.line_search(*args)
            x, u, J, mu, delta, gain, flags, active = (
                self._line_search(*args) if compiled is None else compiled)
        return x, u, J, mu, delta, gain, K, grad, flags, active, costates

    def solve(self, x0: torch.Tensor, u_init: torch.Tensor, cost: QuadraticCost,
              max_iterations: int | None = None, mu: torch.Tensor | None = None,
              x_init: torch.Tensor | None = None, dynamics=None,
              profile: Profile | None = None, free: torch.Tensor | None = None,
              limits: torch.Tensor | None = None,
              second_order: torch.Tensor | None = None,
              costates: torch.Tensor | None = None) -> SolverResult:
        """Minimize ``cost`` from ``x0 [B, n]``, starting at ``u_init [B, N, m]``.

        Args:
            x_init: ``[B, N+1, n]``, if given, the rollout of ``u_init`` from ``x0`` (saves
                that rollout when the caller has it, e.g. between ADMM iterations).
            mu: ``[B]`` initial regularization (to continue a warm solve).
            second_order: ``[B]`` bool, scenarios that start in the second-order phase
                (e.g. from the shifted plan of a converged solve; default: none).
            costates: ``[B, N, n]`` the costates their first iteration weighs the dynamics'
                Hessians with (e.g. the converged solve's, shifted: see
                :class:`WarmStart`); default zeros, a Gauss-Newton first iteration.
            dynamics: Overrides the solver's dynamics (e.g. a sub-batch of scenarios).
            profile: Accumulates the component times.
            free: Optional ``[B, N, m]`` bool mask of the inputs that may move (the others
                keep their values in ``u_init``), see :func:`riccati`.
            limits: Optional ``[B]`` per-scenario iteration limits (``max_iterations`` still
                bounds them all): a scenario stops at its own, whatever the batch around it.

        Returns:
            :class:`SolverResult` whose ``warm_start`` holds the trajectory, the last
            gains ``K [B, N, m, n+m]``, the final regularization ``mu [B]`` and the last
            pass's costates, and whose ``gradient`` is ``Q_u`` of the last backward pass.
        """
        st = self.settings
        t0 = time.perf_counter()
        dynamics = self.dynamics if dynamics is None else dynamics
        profile = Profile() if profile is None else profile
        max_iterations = st.max_iterations if max_iterations is None else max_iterations
        B, N, m = u_init.shape
        n = x0.shape[-1]
        mu = x0.new_full((B,), st.mu_init) if mu is None else mu.clone()
        delta = torch.ones_like(mu)
        gain = torch.full_like(mu, torch.inf)
        near = torch.zeros_like(mu, dtype=torch.bool) if second_order is None else \
            second_order.clone()
        costates = x0.new_zeros(B, N, n) if costates is None else costates.clone()
        u = u_init.clone()
        if x_init is None:
            with profile("rollout"):
                x_init = self.rollout(dynamics.step, x0, u)
        x = x_init.clone()
        J = self.total(cost, x, u)
        K = x0.new_zeros(B, N, m, n + m)
        grad = torch.zeros_like(u)
        free = None if free is None else free.to(u.dtype)
        failed = ~torch.isfinite(J)
        converged = torch.zeros_like(failed)
        active = ~failed
        iterations = torch.zeros(B, dtype=torch.long, device=x0.device)
        whole_batch_iterations = 0
        batch = SubBatch(dynamics, B)
        for _ in range(max_iterations):
            if limits is not None:
                active = active & (iterations + whole_batch_iterations < limits)
            left = int(active.sum())
            if left == 0:
                break
            if left == B:                 # nobody has left yet: no gather, no scatter
                x, u, J, mu, delta, gain, K, grad, flags, active, costates = self._iterate(
                    dynamics, cost, x, u, J, mu, delta, gain, profile, free,
                    (converged, failed, near), costates)
                converged, failed, near = flags
                whole_batch_iterations += 1
                continue
            sub_dyn = batch.dynamics(active.nonzero().squeeze(1))
            idx = batch.index                       # every scenario where none can leave
            sub_cost = cost if len(idx) == B else cost.select(idx)
            xs, us, Js, mus, deltas, gains, Ks, grads, flags, _, lams = self._iterate(
                sub_dyn, sub_cost, x[idx], u[idx], J[idx], mu[idx], delta[idx], gain[idx],
                profile, None if free is None else free[idx],
                (converged[idx], failed[idx], near[idx]), costates[idx])
            keep = active[idx]                               # scenarios frozen in place
            w3 = keep[:, None, None]
            x[idx] = torch.where(w3, xs, x[idx])
            u[idx] = torch.where(w3, us, u[idx])
            J[idx] = torch.where(keep, Js, J[idx])
            mu[idx] = torch.where(keep, mus, mu[idx])
            delta[idx] = torch.where(keep, deltas, delta[idx])
            gain[idx] = torch.where(keep, gains, gain[idx])
            costates[idx] = torch.where(w3, lams, costates[idx])
            K[idx] = torch.where(keep[:, None, None, None], Ks, K[idx])
            grad[idx] = torch.where(w3, grads, grad[idx])
            for all_flags, sub_flags in zip((converged, failed, near), flags):
                all_flags[idx] = torch.where(keep, sub_flags, all_flags[idx])
            iterations[idx] += keep.long()
            active = ~(converged | failed)
        iterations += whole_batch_iterations
        status = torch.full((B,), int(SolverStatus.MAX_ITERATIONS), dtype=torch.long,
                            device=x0.device)
        status[converged] = int(SolverStatus.CONVERGED)
        status[failed & ~converged] = int(SolverStatus.FAILED)
        zeros = x0.new_zeros(B)
        return SolverResult(x=x, u=u, cost=J, status=status, iterations=iterations,
                            primal_residual=zeros, dual_residual=zeros,
                            solve_time=time.perf_counter() - t0,
                            warm_start=WarmStart(x, u, torch.zeros_like(u), K, mu=mu,
                                                 second_order=converged, costates=costates),
                            profile=profile, ilqr_iterations=iterations, gradient=grad)
