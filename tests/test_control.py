import math

import numpy as np
import pytest
import qpsolvers
import torch

from torchdrift.control import (
    ILQR,
    MPC,
    ADMMiLQR,
    ADMMSettings,
    DriftOCP,
    OCPSettings,
    QuadraticCost,
    SolverStatus,
)
from torchdrift.control.ilqr import ILQRSettings
from torchdrift.control.ipopt import IpoptSolver
from torchdrift.control.qp import SmoothingQP
from torchdrift.dynamics.belief import BeliefDynamics, belief
from torchdrift.dynamics.path_errors import PathPreview
from torchdrift.equilibrium import solve_drift_equilibrium
from torchdrift.errors import ParameterError, ShapeError, StateError

try:                                     # only the IPOPT comparisons need CasADi
    import casadi
except ImportError:                      # pragma: no cover - CI installs it
    casadi = None
needs_casadi = pytest.mark.skipif(casadi is None, reason="CasADi/IPOPT not installed")

DELTA = math.radians(-20)
TIGHT = ADMMSettings(max_iterations=400)


def scenarios(radii=(20.0, 30.0, 45.0, 25.0), seed=0):
    eq = solve_drift_equilibrium(1 / torch.tensor(radii), DELTA)
    g = torch.Generator().manual_seed(seed)
    x0 = eq.x + torch.randn(len(radii), 3, generator=g) * torch.tensor([0.5, 0.05, 0.05])
    return x0, eq.x, eq.u


class LinearDynamics:
    def __init__(self, A, B):
        self.A, self.B = A, B

    def step(self, x, u):
        return x @ self.A.T + u @ self.B.T

    def linearize(self, x, u):
        return (self.A.expand(*x.shape[:-1], *self.A.shape),
                self.B.expand(*x.shape[:-1], *self.B.shape))


def test_ilqr_on_linear_quadratic_problem_equals_the_exact_solution():
    g = torch.Generator().manual_seed(0)
    n, m, N, B = 4, 2, 15, 3
    A = torch.eye(n) + 0.1 * torch.randn(n, n, generator=g)
    Bm = torch.randn(n, m, generator=g)
    Q, R = torch.rand(n, generator=g) + 0.1, torch.rand(m, generator=g) + 0.1
    # Per-stage targets (a moving reference).
    xt, ut = torch.randn(B, N + 1, n, generator=g), torch.randn(B, N, m, generator=g)
    x0 = torch.randn(B, n, generator=g)
    P = torch.rand(m, generator=g) + 0.5       # the smoothing term on input increments
    cost = QuadraticCost(Q, torch.zeros(n), 2 * Q, torch.zeros(n), xt, R, ut, P=P)
    res = ILQR(LinearDynamics(A, Bm)).solve(x0, torch.zeros(B, N, m), cost)
    assert res.statuses() == [SolverStatus.CONVERGED] * B
    # Independent reference: the LQ problem as one dense least-squares solve (the Riccati
    # recursion's optimum), u = argmin ||M u + c - x_t||^2_W + ||u - u_t||^2_R + ||D u||^2_P.
    D = np.kron(np.diff(np.eye(N), axis=0), np.eye(m))          # u_{i+1} - u_i rows
    Wp = np.tile(P.numpy(), N - 1)
    for b in range(B):
        M = np.zeros(((N + 1) * n, N * m))
        c = np.zeros((N + 1) * n)
        c[:n] = x0[b].numpy()
        for i in range(N):
            c[(i + 1) * n:(i + 2) * n] = A.numpy() @ c[i * n:(i + 1) * n]
            M[(i + 1) * n:(i + 2) * n] = A.numpy() @ M[i * n:(i + 1) * n]
            M[(i + 1) * n:(i + 2) * n, i * m:(i + 1) * m] += Bm.numpy()
        W = np.concatenate((np.tile(Q.numpy(), N), 2 * Q.numpy()))
        H = 2 * (M.T * W) @ M + 2 * np.kron(np.eye(N), np.diag(R.numpy())) + 2 * (D.T * Wp) @ D
        grad = 2 * (M.T * W) @ (c - xt[b].numpy().ravel()) - 2 * (
            R.numpy() * ut[b].numpy()).ravel()
        u_opt, u_ilqr = np.linalg.solve(H, -grad), res.u[b].numpy().ravel()
        # A cost-based stopping rule resolves u to ~sqrt(roundoff of J / curvature): the
        # iLQR stops where a step gains less than the cost's last digits (measured: 2e-8
        # from the optimum in u on one CPU, 1e-14 on another, cost equal to 1e-16).
        J_opt, J_ilqr = (0.5 * v @ H @ v + grad @ v for v in (u_opt, u_ilqr))
        assert abs(J_ilqr - J_opt) <= 1e-13 * abs(J_opt)
        np.testing.assert_allclose(u_ilqr, u_opt, atol=1e-7)
    # Restarted at its optimum, one backward pass predicts no decrease: converged, the
    # iterate kept, no line search rolled out.
    again = ILQR(LinearDynamics(A, Bm)).solve(x0, res.u, cost, x_init=res.x)
    assert again.statuses() == [SolverStatus.CONVERGED] * B
    assert again.iterations.tolist() == [1] * B and torch.equal(again.u, res.u)
    assert "rollout" not in again.profile.seconds and "backward" in again.profile.seconds


@pytest.mark.parametrize("shape", [(1, 20, 6), (3, 7, 9)])
def test_the_compiled_riccati_recursion_equals_the_numpy_one(shape):
    # The numba recursion (float64, two inputs) against the array-op recursion it replaces
    # on the CPU, with and without the free-input mask and the DDP term, on random SPD
    # problems; and an indefinite Q_uu flagged in both.
    from torchdrift.control import native
    from torchdrift.control.ilqr import _riccati, _solve_spd_2x2

    assert native.AVAILABLE
    g = np.random.default_rng(1)
    B, N, n = shape
    nz, nj = n + 2, n + 4
    F = 0.3 * g.standard_normal((B, N, nz, nj))
    L = g.standard_normal((B, N, nj, nj))
    lj, ljj = g.standard_normal((B, N, nj)), L @ L.swapaxes(-1, -2) + np.eye(nj)
    vx, vxx = g.standard_normal((B, nz)), np.tile(np.eye(nz), (B, 1, 1))
    mu = np.full(B, 1e-6)
    free = (g.random((B, N, 2)) > 0.3).astype(float)
    C = 0.01 * g.standard_normal((B, N, nj, nj))
    singular = ljj.copy()
    singular[0, N // 2, nz:, nz:] = -1e3 * np.eye(2)             # Q_uu negative definite
    sparse = F * (g.random(F.shape) > 0.7)       # the kernel skips F's zeros (the belief's)
    for Fk, free_, Czz, l2 in ((F, None, None, ljj), (F, free, C + C.swapaxes(-1, -2), ljj),
                               (sparse, free, None, ljj), (F, None, None, singular)):
        ref = _riccati(Fk, lj, l2, vx, vxx, 0 * mu, free_, Czz, np, _solve_spd_2x2, np.eye(2))
        out = native.riccati_two_inputs(Fk, lj, l2, vx, vxx, 0 * mu, free_, Czz)
        for a, b in zip(ref, out, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    assert bool(out[4][0]) and not out[4][1:].any()          # the indefinite stage flagged
    # Inert states (held, uncoupled: the variances of a model with no residual) are left
    # out of the products: the same results, zero gains on them; one coupling anywhere (a
    # DDP entry in one stage) and the state is not inert.
    inert = F.copy()
    held = [1, n - 1]
    for j in held:
        inert[..., j, :], inert[..., :, j] = 0.0, 0.0
        inert[..., j, j] = 1.0
    diagonal = ljj.copy()
    for j in held:
        cross = diagonal[..., j, j].copy()
        diagonal[..., j, :], diagonal[..., :, j] = 0.0, 0.0
        diagonal[..., j, j] = cross
    coupled = np.zeros((B, N, nj, nj))
    coupled[:, N - 1, held[0], 0] = coupled[:, N - 1, 0, held[0]] = 0.3
    for Czz in (None, coupled):
        ref = _riccati(inert, lj, diagonal, vx, vxx, mu, None, Czz, np, _solve_spd_2x2,
                       np.eye(2))
        out = native.riccati_two_inputs(inert, lj, diagonal, vx, vxx, mu, None, Czz)
        for a, b in zip(ref, out, strict=True):
            np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
        if Czz is None:
            assert (out[1][..., held] == 0).all()
            # V_x after stage 0: the terminal gradient and the gradients of stages 1..N-1
            np.testing.assert_allclose(out[6][:, 0, held],
                                       vx[:, held] + lj[:, 1:, held].sum(1), rtol=1e-12)
        else:
            assert (out[1][:, :, :, held[0]] != 0).any()



@pytest.mark.parametrize("smoothing", ["none", "within", "from_applied"])
def test_the_compiled_lq_backward_equals_the_torch_assembly(smoothing):
    # The one-call backward pass (the cost's expansion, the augmented Jacobians and the
    # recursion in numba) against augment + QuadraticCost.expansion + riccati on a real
    # linearization of the drift OCP: without the smoothing term, with it inside the
    # horizon only and from the applied input; a per-scenario ADMM penalty, the free-input
    # mask, a DDP term and its Gauss-Newton retry: the same bits.
    from dataclasses import replace

    from torchdrift.control import native
    from torchdrift.control.ilqr import augment, embed_hessian, lq_backward, riccati

    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    B = len(x0)
    ocp = DriftOCP()
    N = ocp.horizon
    u = u_ref[:, None].expand(B, N, 2) + torch.tensor([0.02, 150.0])
    x = ocp.rollout(ocp.initial_belief(x0), u)
    g = torch.Generator().manual_seed(5)
    cost = ocp.quadratic_cost(x_ref, u_ref, u_applied=u_ref + 0.01)
    if smoothing != "from_applied":
        cost = replace(cost, u_prev=None, P=None if smoothing == "none" else cost.P)
    cost = replace(cost, penalty=torch.rand(B, 1, 2, generator=g) * torch.tensor([5.0, 1e-6]),
                   penalty_target=u + 0.01 * torch.randn(B, N, 2, generator=g))
    A, Bm = ocp.dynamics.linearize(x[:, :-1], u)
    H = torch.randn(B, N, 8, 8, generator=g, dtype=torch.float64)
    Czz = embed_hessian(0.01 * (H + H.transpose(-1, -2)), 2)
    free = (torch.rand(B, N, 2, generator=g) > 0.3).double()
    mu = torch.full((B,), 1e-6)
    for args in ((None, None), (free, Czz)):
        fused = native.lq_backward(A, Bm, cost, x, u, mu, *args)
        ref = riccati(augment(A, Bm), *cost.expansion(x, u), mu, *args)
        for a, b in zip(fused, ref, strict=True):
            np.testing.assert_array_equal(a, b.numpy())
    # a DDP term that makes Q_uu indefinite in scenario 0 only: the rows it makes indefinite
    # are retried alone, in the same call, as the torch path's second pass of the batch
    bent = Czz * torch.tensor([1.0, 1e-6, 1e-6]).reshape(-1, 1, 1, 1)   # small: definite
    retry = torch.ones(B, dtype=torch.bool)
    fused = native.lq_backward(A, Bm, cost, x, u, mu, free, bent, retry)
    indefinite = riccati(augment(A, Bm), *cost.expansion(x, u), mu, free, bent)[4]
    assert indefinite[0] and not indefinite.all()
    ref = riccati(augment(A, Bm), *cost.expansion(x, u), mu, free,
                  bent * (~indefinite).double().reshape(-1, 1, 1, 1))
    assert not ref[4].any()
    for a, b in zip(fused, ref, strict=True):
        np.testing.assert_array_equal(a, b.numpy())
    traced_mu = mu.clone().requires_grad_(True)                  # autograd: the torch path
    for a, b in zip(lq_backward(A, Bm, cost, x, u, traced_mu, free, bent, retry), ref,
                    strict=True):
        torch.testing.assert_close(a.detach(), b, rtol=1e-12, atol=1e-12)
    # with damping, an indefinite row's term is scaled down before it is dropped: the
    # first factor of the ladder whose pass is definite (here the third, 1/8), in both
    # paths; the Gauss-Newton pass where none is
    softly = Czz * torch.tensor([1.6e-4, 1e-6, 1e-6]).reshape(-1, 1, 1, 1)
    damping = (0.5, 0.25, 0.125, 0.0625)
    for term, ladder_of in ((softly, damping), (bent, (0.5,))):
        indefinite = retry.clone()
        scale = torch.ones(B, dtype=torch.float64)
        for factor in (1.0, *ladder_of, 0.0):
            scale = torch.where(indefinite, factor, scale)
            ladder = riccati(augment(A, Bm), *cost.expansion(x, u), mu, free,
                             term * scale.reshape(-1, 1, 1, 1))
            indefinite = indefinite & ladder[4]
        fused = native.lq_backward(A, Bm, cost, x, u, mu, free, term, retry, ladder_of)
        for a, b in zip(fused, ladder, strict=True):
            np.testing.assert_array_equal(a, b.numpy())
        for a, b in zip(lq_backward(A, Bm, cost, x, u, traced_mu, free, term, retry,
                                    ladder_of), ladder, strict=True):
            torch.testing.assert_close(a.detach(), b, rtol=1e-12, atol=1e-12)
        assert float(scale[0]) == (0.125 if term is softly else 0.0)
    assert native.lq_backward(A.float(), Bm, cost, x, u, mu, None, None) is None
    per_scenario = replace(cost, Q=cost.Q.expand(B, -1))        # weights not [n]: torch
    assert native.lq_backward(A, Bm, per_scenario, x, u, mu, None, None) is None
    traced = replace(cost, x_target=cost.x_target.clone().requires_grad_(True))
    assert native.lq_backward(A, Bm, traced, x, u, mu, None, None) is None  # autograd: torch

def _compiled_residual(kind: str):
    """The residuals the compiled rollouts cover, on 3 scenarios."""
    from torchdrift.sim.closed_loop import MaskedResidual

    if kind == "none":
        return None
    gp = AnalyticGP(3)
    if kind == "gp":
        return gp
    # the closed loop's switch: row 0 off, rows 1-2 on with a blend weight, scenarios swapped
    return MaskedResidual(gp.guarded().with_variance_floor(0.1), torch.tensor([False, True, True]),
                          torch.tensor([0, 2, 1]), torch.tensor([1.0, 0.5, 1.0]))


@pytest.mark.parametrize(("path_states", "residual"), [(False, "none"), (True, "none"),
                                                       (False, "gp"), (True, "switched_gp")])
def test_the_compiled_rollouts_equal_torchs(path_states, residual):
    # The numba rollouts (closed-loop with gains and a box, open-loop) against torch's steps
    # (a gradient wanted: not the NumPy path) on per-scenario cars and frictions, a friction
    # ellipse, the path-error states and GP residuals (plain; guarded, floored and switched
    # per row as in the closed loop); a NaN start spoils its own candidate only; another
    # residual or float32 leaves them to the NumPy/torch paths.
    from torchdrift.control import native
    from torchdrift.control.ilqr import _closed_loop_rollout
    from torchdrift.control.ocp import InputBox
    from torchdrift.dynamics import compiled, integrators
    from torchdrift.dynamics.belief import ConstantResidual
    from torchdrift.dynamics.nominal import NominalModel, NominalParams, VehicleParams
    from torchdrift.dynamics.path_errors import PathErrorDynamics
    from torchdrift.params import stack_params

    radii = (20.0, 30.0, 45.0)
    B, S, N = len(radii), 4, 20
    _, x_ref, u_ref = scenarios(radii)
    g = torch.Generator().manual_seed(3)
    params = stack_params([NominalParams(mu=0.9, friction_ellipse_ratio=1.2),
                           NominalParams(vehicle=VehicleParams(m=1400.0),
                                         friction_ellipse_ratio=1.2),
                           NominalParams(friction_ellipse_ratio=1.2)])
    dynamics = BeliefDynamics(NominalModel(params), _compiled_residual(residual))
    n = 6
    if path_states:
        preview = PathPreview(0.05 * torch.rand(B, 41, generator=g), torch.tensor([1.0, 2.0, 0.5]),
                              torch.tensor([0.0, 1.0, -2.0]), torch.zeros(B, 3))
        dynamics, n = PathErrorDynamics(dynamics, preview), 9
    x = torch.zeros(B, N + 1, n)
    x[..., :3], x[..., 3:6] = x_ref[:, None], 1e-3
    x[..., 6:] = 0.5                                         # (no columns without the path)
    u = u_ref[:, None].expand(B, N, 2).clone()
    scale = torch.tensor([0.01, 100.0])
    x0 = x[:, :1].expand(B, S, n) + 0.01 * torch.randn(B, S, n, generator=g)
    x0[1, 2, 0] = math.nan
    u_base = u[:, None] + 0.1 * scale * torch.randn(B, S, N, 2, generator=g)
    K = 0.01 * scale[:, None] * torch.randn(B, N, 2, n + 2, generator=g)
    boxes = (None, InputBox(torch.tensor([-0.4, -2000.0]), torch.tensor([0.4, 2000.0])),
             InputBox(torch.tensor([[-0.3, -500.0]] * B), torch.tensor([[0.3, 500.0]] * B)))
    for box in boxes:
        fast = native.closed_loop_rollout(dynamics.step, x0, x, u, u_base, K, box)
        assert fast is not None
        slow = _closed_loop_rollout(dynamics.step, x0.clone().requires_grad_(True), x, u,
                                    u_base, K, None if box is None else box.clamp, torch)
        for a, b in zip(fast, slow, strict=True):
            torch.testing.assert_close(a, b.detach(), rtol=1e-12, atol=1e-9, equal_nan=True)
        assert fast[0][1, 2, 1:, :3].isnan().all() and fast[0][1, :2].isfinite().all()
        if box is not None:
            assert (fast[1][0] == box.clamp(fast[1])[0]).all()      # inside the box
    u_open = u_base[:, :2]
    open_loop = compiled.rollout(dynamics.step, x0[:, :2], u_open)
    torch.testing.assert_close(open_loop,
                               integrators._rollout(dynamics.step, x0[:, :2], u_open, torch),
                               rtol=1e-12, atol=1e-9, equal_nan=True)
    if residual != "none":                                  # the residual was in the loop
        nominal = BeliefDynamics(dynamics.nominal)
        if path_states:
            nominal = PathErrorDynamics(nominal, preview)
        apart = (open_loop - compiled.rollout(nominal.step, x0[:, :2], u_open)).abs()
        assert apart[..., 1:, :6].nan_to_num().amax() > 1e-6
    assert compiled.ROWS_MATCH_PARAMS       # a new parameter field needs its theta column
    offset = BeliefDynamics(residual=ConstantResidual(torch.tensor([0.1, 0.0, 0.0])))
    assert native.closed_loop_rollout(offset.step, x0[..., :6], x[..., :6], u, u_base,
                                      K[..., :8]) is None
    assert compiled.rollout(dynamics.step, x0.float(), u_open.float()) is None


@pytest.mark.parametrize("path_states", [False, True])
def test_the_compiled_line_search_equals_torchs(path_states):
    # The compiled line search (rollouts, costs, choice, LM schedule in one call) against
    # torch's on a real backward pass of the drift OCP, with the smoothing from the applied
    # input and a per-scenario ADMM penalty; one scenario with an indefinite Q_uu, one
    # whose backward pass predicts no decrease, one at the LM limit, one whose step is an
    # eighth of its Newton step (the extensions take a longer one): every output equal.
    from dataclasses import replace

    from torchdrift.control import native
    from torchdrift.control.ilqr import line_search
    from torchdrift.control.result import Profile
    from torchdrift.dynamics.path_errors import PathErrorDynamics

    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0, 25.0, 35.0, 28.0))
    B, N = len(x0), 20
    ocp = DriftOCP(settings=OCPSettings(path_states=path_states, smooth_from_applied=True))
    if path_states:
        preview = PathPreview(0.04 + 0.01 * torch.rand(B, 41), torch.ones(B), torch.zeros(B),
                              0.3 * torch.ones(B, 3))
        ocp.dynamics.set_preview(preview)
        assert isinstance(ocp.dynamics, PathErrorDynamics)
    u = u_ref[:, None].expand(B, N, 2) + torch.tensor([0.02, 150.0])
    x = ocp.rollout(ocp.initial_belief(x0), u)
    g = torch.Generator().manual_seed(4)
    cost = replace(ocp.quadratic_cost(x_ref, u_ref, u_applied=u_ref + 0.01),
                   penalty=torch.rand(B, 1, 2, generator=g) * torch.tensor([5.0, 1e-6]),
                   penalty_target=u + 0.01 * torch.randn(B, N, 2, generator=g))
    J = cost.total(x, u)
    ilqr = ILQR(ocp.dynamics)
    mu = torch.full((B,), 1e-6)
    k, K, dV1, dV2, bad, _, _ = ilqr.backward(ocp.dynamics, cost, x, u, mu, Profile())
    bad[1] = True                                               # indefinite: no step
    dV1[2], dV2[2] = -1e-12 * J[2], 0.0                         # flat: converged, no step
    bad[3], mu[3] = True, 1e10                                  # no step at the LM limit
    k[5], dV1[5], dV2[5] = k[5] / 8, dV1[5] / 8, dV2[5] / 64    # a short step: extended
    flags = (torch.zeros(B, dtype=torch.bool), torch.zeros(B, dtype=torch.bool),
             torch.tensor([False, True, False, False, True, True]))  # rows 4, 5: near,
    gain = torch.tensor([torch.inf, 1.0, 1.0, 1.0, 1e-2, 1.0]) * J  # the fit's stop, the tail
    args = (ocp.dynamics.step, cost, ilqr.settings, x, u, J, k, K, dV1, dV2, bad, mu,
            torch.ones(B), gain, flags)
    fast = native.line_search(*args)
    assert fast is not None
    slow = line_search(*args[:3], x.clone().requires_grad_(True), *args[4:])
    for a, b in zip((*fast[:6], *fast[6], fast[7]), (*slow[:6], *slow[6], slow[7]),
                    strict=True):
        torch.testing.assert_close(a, b.detach(), rtol=1e-12, atol=1e-12)
    converged, failed, _ = fast[6]
    assert bool(converged[2]) and not bool(converged[1] | failed[1]) and bool(failed[3])
    assert (fast[2][[0, 4, 5]] < J[[0, 4, 5]]).all()            # the others took a step
    step = (fast[1][5, 0] - u[5, 0]) / k[5, 0]                  # the first stage's: a k
    assert 2.0 <= float(step[0]) <= 64.0
    torch.testing.assert_close(step[1], step[0], rtol=1e-9, atol=0)
    plain = native.line_search(args[0], args[1], replace(ilqr.settings, step_extensions=0),
                               *args[3:])                        # off: the full step
    torch.testing.assert_close((plain[1][5, 0] - u[5, 0]) / k[5, 0], torch.ones(2),
                               rtol=1e-9, atol=0)
    with pytest.raises(ParameterError, match="step_extensions"):
        ILQRSettings(step_extensions=-1)
    assert native.line_search(*args[:3], x.float(), *args[4:]) is None


def test_the_line_search_fit_picks_the_lower_end_of_an_exact_quadratic():
    # Along a line whose cost is exactly J + g a + c a^2, the fit through J, the slope g and
    # the cost at a is that quadratic: it prefers a to a' exactly where a' costs more.
    from torchdrift.control import native
    from torchdrift.control.native import fit_prefers

    g = torch.Generator().manual_seed(3)
    slope = -torch.rand(200, generator=g) - 0.1
    curvature = torch.randn(200, generator=g)
    a, a_next = torch.rand(200, generator=g) * 0.9 + 0.1, torch.rand(200, generator=g)

    def cost(t):
        return slope * t + curvature * t * t                      # J = 0

    prefers = fit_prefers(a, a_next, -cost(a), slope)
    assert torch.equal(prefers, cost(a_next) >= cost(a))
    assert 0 < int(prefers.sum()) < 200                          # both outcomes drawn
    # the kernel's (numba's where it runs) on floats
    assert [bool(native._fit_prefers(float(a[i]), float(a_next[i]), float(-cost(a)[i]),
                                     float(slope[i]))) for i in range(200)] == prefers.tolist()


def test_ilqr_stopped_by_the_tail_of_its_gains_is_within_tol_of_the_optimum():
    # The geometric tail of the gains stops a converging scenario one confirming iteration
    # early: its cost within tol |J| of the one a far tighter tolerance reaches.
    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0, 25.0), seed=2)
    ocp = DriftOCP()
    cost = ocp.quadratic_cost(x_ref, u_ref)
    u0 = u_ref[:, None].expand(-1, ocp.settings.horizon, -1)
    start = ocp.initial_belief(x0)
    solver = ILQR(ocp.dynamics)
    ours = solver.solve(start, u0, cost)
    tight = ILQR(ocp.dynamics, ILQRSettings(tol=1e-14, max_iterations=200)).solve(
        start, u0, cost)
    assert ours.statuses() == [SolverStatus.CONVERGED] * 4
    tol = solver.settings.tol
    assert ((ours.cost - tight.cost).abs() <= tol * tight.cost.abs()).all()
    # the last step gained more than tol |J| where the tail stopped it (one row at least)
    before = torch.stack([solver.solve(start[b:b + 1], u0[b:b + 1], cost.select(
        torch.tensor([b])), max_iterations=int(ours.iterations[b]) - 1).cost[0]
        for b in range(4)])
    assert ((before - ours.cost) > tol * ours.cost.abs()).any()


def test_a_converged_plan_starts_its_shifted_successor_in_the_second_order_phase():
    # The warm start of a converged solve flags its rows; from the shifted plan, a solve
    # that starts second order reaches the Gauss-Newton start's optimum in fewer
    # iterations (Gauss-Newton's first steps overshoot a curved model: a GP residual),
    # and fewer again where its first iteration weighs the Hessians with the plan's
    # costates (shifted) instead of taking Gauss-Newton's step (measured 54 / 43).
    from torchdrift.bench import benchmark_gp

    trainer = benchmark_gp()
    x0, x_ref, u_ref = scenarios((22.0, 30.0, 38.0, 26.0), seed=3)
    ocp = DriftOCP(BeliefDynamics(residual=trainer.posterior().expand(4)))
    first = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    assert torch.equal(first.warm_start.second_order,
                       first.status == int(SolverStatus.CONVERGED))
    assert bool(first.warm_start.second_order.all())
    warm = first.warm_start.shifted()
    x1 = ocp.dynamics.step(belief(x0), first.u[:, 0]) + torch.tensor(
        [0.3, 0.02, 0.02, 0.0, 0.0, 0.0])                          # a disturbance
    cost = ocp.quadratic_cost(x_ref, u_ref)
    solver = ILQR(ocp.dynamics)
    assert warm.costates.shape == (4, ocp.horizon, 6)
    runs = [solver.solve(x1, warm.u, cost, mu=warm.mu, second_order=flags, costates=lam)
            for flags, lam in ((None, None), (warm.second_order, None),
                               (warm.second_order, warm.costates))]
    gn, ddp, carried = runs
    assert gn.statuses() == ddp.statuses() == carried.statuses() == (
        [SolverStatus.CONVERGED] * 4)
    for run in (ddp, carried):
        torch.testing.assert_close(run.cost, gn.cost, rtol=1e-8, atol=0)
    assert int(carried.iterations.sum()) < int(ddp.iterations.sum()) < int(
        gn.iterations.sum())


def test_a_kernel_that_does_not_compile_leaves_its_numpy_path(monkeypatch):
    # A numba release that types a kernel differently must not lose a run: one warning,
    # and the NumPy/torch paths give the same solution.
    from numba.core.errors import TypingError

    from torchdrift.control import native
    from torchdrift.dynamics import backends, compiled

    def broken(*args):
        raise TypingError("typed differently by this numba")

    x0, x_ref, u_ref = scenarios((25.0, 40.0))
    ocp = DriftOCP()
    ref = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    for name in ("_open_loop_kernel", "_derivatives_kernel"):
        monkeypatch.setattr(compiled, name, broken)
    for name in ("_rollout_kernel", "_line_search_kernel", "_kernel"):
        monkeypatch.setattr(native, name, broken)
    monkeypatch.setattr(backends, "_FAILED_KERNELS", set())
    with pytest.warns(RuntimeWarning, match="did not compile"):
        out = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    assert out.statuses() == ref.statuses()
    torch.testing.assert_close(out.u, ref.u, rtol=1e-7, atol=1e-8)


def test_the_kernel_cache_is_keyed_on_every_model_source(tmp_path, monkeypatch):
    # numba keys a cached kernel on its own file; the kernels inline the models' code from
    # other files, so torchdrift's locator keys them on all of those: an edited tire model
    # recompiles instead of serving stale machine code.
    from numba.core import caching

    from torchdrift.dynamics import backends, compiled

    impl = caching.CompileResultCacheImpl(compiled._derivatives_kernel.py_func)
    assert type(impl.locator).__name__.startswith("KernelSources")
    assert impl.locator.get_source_stamp() == backends.kernel_sources_digest()
    model = tmp_path / "dynamics" / "tires.py"
    model.parent.mkdir()
    model.write_text("B = 12.55\n")
    monkeypatch.setattr(backends, "_PACKAGE", tmp_path)
    before = backends.kernel_sources_digest()
    model.write_text("B = 10.0\n")
    assert backends.kernel_sources_digest() != before


def test_belief_jacobians_match_finite_differences():
    x0, _, u_ref = scenarios()
    dyn = BeliefDynamics()
    xbar = torch.cat((x0, torch.rand(4, 3) * 0.01), -1)[:, None]
    u = u_ref[:, None] + torch.tensor([0.02, 100.0])
    A, Bm = dyn.linearize(xbar, u)
    eps = 1e-6
    for j in range(6):
        d = torch.zeros(6)
        d[j] = eps
        fd = (dyn.step(xbar + d, u) - dyn.step(xbar - d, u)) / (2 * eps)
        torch.testing.assert_close(A[..., j], fd, rtol=1e-6, atol=1e-7)
    for j, h in ((0, 1e-7), (1, 1e-2)):
        d = torch.zeros(2)
        d[j] = h
        fd = (dyn.step(xbar, u + d) - dyn.step(xbar, u - d)) / (2 * h)
        torch.testing.assert_close(Bm[..., j], fd, rtol=1e-5, atol=1e-9)


def test_qp_step_matches_an_independent_qp_solver():
    N = 20
    lower, upper = torch.tensor([-1.0, -0.8]), torch.tensor([1.0, 1.2])
    qp = SmoothingQP(N, torch.tensor([3.6, 4.9]), lower, upper)
    rho = torch.full((5,), 10.0)
    H_all = qp.hessians(rho)
    g = torch.Generator().manual_seed(2)
    target = torch.randn(5, N, 2, generator=g) * 1.2      # many bounds active
    target[0] *= 0.1                                     # one scenario with none active
    v = qp.solve(target, rho)
    assert qp.proxsuite_solves > 0
    for b in range(5):
        for j in range(2):
            H = H_all[b, j].numpy()
            q = -10.0 * target[b, :, j].numpy()
            ref = qpsolvers.solve_qp(H, q, lb=np.full(N, float(lower[j])),
                                     ub=np.full(N, float(upper[j])), solver="quadprog")
            np.testing.assert_allclose(v[b, :, j].numpy(), ref, atol=1e-7)
    # the warm-started second solve agrees too
    v2 = qp.solve(target + 0.01, rho)
    ref = qpsolvers.solve_qp(H_all[1, 0].numpy(), -10.0 * (target[1, :, 0] + 0.01).numpy(),
                             lb=np.full(N, -1.0), ub=np.full(N, 1.0), solver="quadprog")
    np.testing.assert_allclose(v2[1, :, 0].numpy(), ref, atol=1e-7)


@pytest.mark.parametrize("split", ["exact", "paper"])
@pytest.mark.parametrize("settings", [OCPSettings(), OCPSettings(u_min=(-0.6, -6000.0),
                                                                 u_max=(0.6, 2600.0))])
@needs_casadi
def test_admm_ilqr_matches_ipopt_on_the_nominal_ocp(settings, split):
    x0, x_ref, u_ref = scenarios()
    ocp = DriftOCP(settings=settings)
    ours = ADMMiLQR(ocp, ADMMSettings(max_iterations=400, split=split)).solve(x0, x_ref, u_ref)
    ref = IpoptSolver(ocp).solve(x0, x_ref, u_ref)
    assert ref.statuses() == [SolverStatus.CONVERGED] * 4
    assert ours.statuses() == [SolverStatus.CONVERGED] * 4
    gap = (ours.cost - ref.cost) / ref.cost
    assert gap.abs().max() < 1e-3, gap
    lo, hi = torch.tensor(settings.u_min), torch.tensor(settings.u_max)
    assert ((ours.u >= lo) & (ours.u <= hi)).all()
    if settings.u_max[1] < 3000:  # the force bound binds: the bound case was exercised
        assert ((ours.u[..., 1] - 2600.0).abs() < 1e-6).any()


@needs_casadi
def test_an_optimum_inside_the_box_needs_no_admm_iteration():
    x0, x_ref, u_ref = scenarios()
    ocp = DriftOCP()
    ours = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    assert ours.statuses() == [SolverStatus.CONVERGED] * 4
    assert (ours.iterations == 0).all()          # solved by the first, penalty-free w-step
    assert (ocp.violation(ours.u) == 0).all()
    ref = IpoptSolver(ocp).solve(x0, x_ref, u_ref)
    assert ((ours.cost - ref.cost) / ref.cost).abs().max() < 1e-6


def test_a_first_w_step_stopped_by_its_limit_continues_without_admm_iterations():
    # Two iLQR iterations cannot solve these problems; the first w-step (a polish with no
    # bound held) is continued where it stopped, so no ADMM iteration runs (each would
    # pull the iterate back toward the last one by its penalty) and the optimum is the
    # one found without the limit.
    x0, x_ref, u_ref = scenarios()
    ocp = DriftOCP()
    short = ADMMiLQR(ocp, ADMMSettings(first_iterations=2)).solve(x0, x_ref, u_ref)
    free = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    assert (free.ilqr_iterations > 2).all()
    assert short.statuses() == [SolverStatus.CONVERGED] * 4
    assert (short.iterations == 0).all()
    torch.testing.assert_close(short.cost, free.cost, rtol=1e-8, atol=0)


@needs_casadi
def test_a_binding_box_converges_along_a_warm_started_sequence():
    # The steering bound binds (delta <= -0.30 rad at R = 20 m needs ~ -0.35 rad).
    settings = OCPSettings(u_min=(-0.30, -6000.0), u_max=(0.6, 8000.0))
    ocp = DriftOCP(settings=settings)
    x0, x_ref, u_ref = scenarios((20.0,))
    solver, ipopt = ADMMiLQR(ocp), IpoptSolver(ocp)
    warm, x = None, x0
    for _ in range(4):
        ours = solver.solve(x, x_ref, u_ref, warm_start=warm)
        ref = ipopt.solve(x, x_ref, u_ref)
        assert ours.statuses() == [SolverStatus.CONVERGED]
        # Nonconvex: IPOPT (warm-started from its own last solution) stops in local minima
        # 50-80 % above ours here; ours is never worse.
        assert float(ours.cost) <= float(ref.cost) * (1 + 1e-6)
        assert ((ours.u[..., 0] + 0.30).abs() < 1e-9).any()      # on the bound
        warm = ours.warm_start.shifted()
        x = ocp.dynamics.step(belief(x), ours.u[:, 0])[:, :3]
    assert int(ours.iterations) <= 5     # the warm active set: few ADMM iterations


def test_a_polished_solution_hands_its_active_set_to_the_next_solve():
    # carry_active_set: an accepted polish sets the duals to its KKT multipliers, outward
    # on the inputs held on the bound, zero elsewhere; a solve warm-started from it holds
    # the same inputs in its first polish (without them, it first solves the unconstrained
    # problem, then refines the set: 12-17 iLQR iterations a step of the benchmark's
    # binding box, 4-10 with them).
    settings = OCPSettings(u_min=(-0.30, -6000.0), u_max=(0.6, 8000.0))
    ocp = DriftOCP(settings=settings)
    x0, x_ref, u_ref = scenarios((20.0,))
    solver = ADMMiLQR(ocp, ADMMSettings(carry_active_set=True))
    first = solver.solve(x0, x_ref, u_ref)
    assert first.statuses() == [SolverStatus.CONVERGED]
    on_bound = (first.u[..., 0] + 0.30).abs() < 1e-9
    y = first.warm_start.y
    assert bool(on_bound.any()) and (y[..., 0][on_bound] < 0).all()
    assert (y[..., 0][~on_bound] == 0).all() and (y[..., 1] == 0).all()
    again = solver.solve(x0, x_ref, u_ref, warm_start=first.warm_start)
    assert again.statuses() == [SolverStatus.CONVERGED]
    assert int(again.ilqr_iterations) < int(first.ilqr_iterations)
    assert int(again.ilqr_iterations) <= 2
    torch.testing.assert_close(again.u, first.u, rtol=0, atol=1e-8)


def test_an_ilqr_budget_stops_the_slow_scenario_and_leaves_the_others():
    # The force bound binds for 20 m only; the budget falls between the scenarios' needs.
    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    ocp = DriftOCP(settings=OCPSettings(u_min=(-0.6, -6000.0), u_max=(0.6, 3100.0)))
    free = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    needs = free.ilqr_iterations
    budget = int(needs.min()) + 2
    assert int(needs.max()) > budget + 2           # a budget that binds somewhere
    capped = ADMMiLQR(ocp, ADMMSettings(ilqr_budget=budget)).solve(x0, x_ref, u_ref)
    slow = needs > budget
    assert (capped.status[slow] == int(SolverStatus.MAX_ITERATIONS)).all()
    assert (capped.ilqr_iterations[slow] <= budget).all()
    assert (capped.status[~slow] == int(SolverStatus.CONVERGED)).all()
    torch.testing.assert_close(capped.u[~slow], free.u[~slow], rtol=0, atol=1e-10)
    assert (ocp.violation(capped.u) == 0).all() and torch.isfinite(capped.u).all()
    assert (capped.cost[slow] >= free.cost[slow] - 1e-12).all()
    for b in slow.nonzero().flatten().tolist():           # where it stops alone
        alone = ADMMiLQR(ocp, ADMMSettings(ilqr_budget=budget)).solve(
            x0[b:b + 1], x_ref[b:b + 1], u_ref[b:b + 1])
        assert int(alone.ilqr_iterations[0]) == int(capped.ilqr_iterations[b])
        torch.testing.assert_close(alone.u[0], capped.u[b], rtol=0, atol=1e-10)
    with pytest.raises(ParameterError, match="ilqr_budget"):
        ADMMSettings(ilqr_budget=0)


def test_the_paper_split_takes_any_qpsolvers_solver_by_name():
    x0, x_ref, u_ref = scenarios((20.0, 30.0))
    ocp = DriftOCP(settings=OCPSettings(u_min=(-0.6, -6000.0), u_max=(0.6, 2600.0)))
    prox = ADMMiLQR(ocp, ADMMSettings(split="paper")).solve(x0, x_ref, u_ref)
    quad = ADMMiLQR(ocp, ADMMSettings(split="paper", qp_solver="quadprog")).solve(
        x0, x_ref, u_ref)
    torch.testing.assert_close(quad.u, prox.u, rtol=1e-7, atol=1e-6)
    with pytest.raises(ParameterError, match="not available"):
        ADMMiLQR(ocp, ADMMSettings(split="paper", qp_solver="no-such-solver")).solve(
            x0, x_ref, u_ref)
    with pytest.raises(ParameterError, match="split"):
        ADMMSettings(split="fast")
    with pytest.raises(ParameterError, match="rho_update_every"):
        ADMMSettings(rho_update_every=0)


@needs_casadi
def test_admm_ilqr_keeps_the_drift_from_the_protocol_start():
    # The protocol's start (paper Sec. V-A): 12 m/s with the R = 20 m equilibrium's slip
    # and yaw rate, no warm start. u_ref open loop spins the car; a consensus that
    # started there converged to a local minimum 6x IPOPT's cost that drops the drift.
    eq = solve_drift_equilibrium(torch.tensor([1 / 20.0]), DELTA)
    x0 = eq.x.clone()
    x0[:, 0] = 12.0
    ours = ADMMiLQR(DriftOCP(), ADMMSettings(max_iterations=40)).solve(x0, eq.x, eq.u)
    ref = IpoptSolver(DriftOCP()).solve(x0, eq.x, eq.u)
    assert float((ours.cost - ref.cost).abs() / ref.cost) < 1e-3
    assert (ours.x[0, :, 1] < -0.3).all()   # still drifting over the whole horizon


@needs_casadi
def test_admm_ilqr_matches_ipopt_with_per_stage_references():
    # A reference that moves over the horizon (the curvature ahead goes 20 -> 40 m).
    N = OCPSettings().horizon
    radii = torch.linspace(20.0, 40.0, N + 1)
    eq = solve_drift_equilibrium(1 / radii, DELTA)
    x_ref, u_ref = eq.x[None], eq.u[None, :-1]
    x0 = eq.x[:1] + torch.tensor([[-0.5, 0.03, -0.02]])
    ocp = DriftOCP()
    ours = ADMMiLQR(ocp, TIGHT).solve(x0, x_ref, u_ref)
    ref = IpoptSolver(ocp).solve(x0, x_ref, u_ref)
    # Nonconvex: from its default start IPOPT stops in a local minimum 4 % above ours.
    assert float(ours.cost) <= float(ref.cost) * (1 + 1e-3)
    constant = ADMMiLQR(ocp, TIGHT).solve(x0, x_ref[:, 0], u_ref[:, 0])
    assert (ours.x[0, -1, 0] - constant.x[0, -1, 0]) > 2.0   # it speeds up for the 40 m arc
    with pytest.raises(ShapeError, match="x_ref"):
        ADMMiLQR(ocp).solve(x0, x_ref[:, :5], u_ref)


def AnalyticGP(B):
    """A GP posterior fit on synthetic plant data (one per scenario)."""
    from torchdrift.gp import GPTrainer, TrainerSettings
    from torchdrift.sim.synthetic import lqr_lap

    lap = lqr_lap(torch.linspace(20.0, 40.0, B), steps=60, seed=3)
    trainer = GPTrainer(B, TrainerSettings(capacity=15, iterations=20, restarts=0))
    trainer.update(lap.x, lap.u, lap.x_next, lap.valid)
    return trainer.posterior()


class AnalyticResidual:
    """A smooth known residual with torch and CasADi forms (stands in for a GP here)."""

    def __init__(self, scale):
        self.scale = scale  # [B]

    def __call__(self, x, u):
        s = self.scale.reshape(-1, *([1] * (x.ndim - 1)))
        mean = s * torch.stack((0.02 * torch.tanh(x[..., 1] + 0.4), 0.01 * torch.sin(u[..., 0]),
                                -0.005 * (x[..., 2] - 0.5)), -1)
        var = 1e-4 * (1 + torch.stack((x[..., 1] ** 2, u[..., 0] ** 2, x[..., 2] ** 2), -1))
        return mean, var

    def casadi_export(self):
        x, u, th = casadi.SX.sym("x", 3), casadi.SX.sym("u", 2), casadi.SX.sym("th", 1)
        mean = th[0] * casadi.vertcat(0.02 * casadi.tanh(x[1] + 0.4), 0.01 * casadi.sin(u[0]),
                                      -0.005 * (x[2] - 0.5))
        var = 1e-4 * (1 + casadi.vertcat(x[1] ** 2, u[0] ** 2, x[2] ** 2))
        return casadi.Function("g", [x, u, th], [mean, var]), self.scale[:, None].numpy()


@needs_casadi
@pytest.mark.parametrize("variance_weight", [1.0, 50.0])
def test_admm_ilqr_matches_ipopt_with_a_residual_model(variance_weight):
    x0, x_ref, u_ref = scenarios()
    residual = AnalyticResidual(torch.tensor([1.0, -1.0, 0.5, 2.0]))
    ocp = DriftOCP(BeliefDynamics(residual=residual), OCPSettings(variance_weight=variance_weight))
    ours = ADMMiLQR(ocp, TIGHT).solve(x0, x_ref, u_ref)
    ref = IpoptSolver(ocp).solve(x0, x_ref, u_ref)
    assert ours.statuses() == [SolverStatus.CONVERGED] * 4
    gap = (ours.cost - ref.cost) / ref.cost
    assert gap.abs().max() < 1e-3, gap
    assert (ours.x[:, -1, 3:] > 0).all()  # the variance grows along the horizon


class CountingDynamics(BeliefDynamics):
    """Belief dynamics that record the batch sizes their Jacobians are taken at."""

    def __init__(self, sizes, **kwargs):
        super().__init__(**kwargs)
        self.sizes = sizes

    def linearize(self, xbar, u):
        self.sizes.append(xbar.shape[0])
        return super().linearize(xbar, u)

    def select(self, index):
        sub = super().select(index)
        return CountingDynamics(self.sizes, nominal=sub.nominal, residual=sub.residual)


@pytest.mark.parametrize("residual", [None, AnalyticGP])
def test_batch_equals_stacked_single_solves_and_converged_scenarios_leave(residual):
    # A force bound that binds for the 20 m scenario only: the others are solved by the
    # first w-step and leave the batch while the 20 m one refines its active set.
    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    ocp_settings = OCPSettings(u_min=(-0.6, -6000.0), u_max=(0.6, 3100.0))
    gp = None if residual is None else residual(3)
    sizes = []
    solver = ADMMiLQR(DriftOCP(CountingDynamics(sizes, residual=gp), ocp_settings))
    batched = solver.solve(x0, x_ref, u_ref)
    assert ((batched.u[0, :, 1] - 3100.0).abs() < 1e-9).any()        # binds for 20 m
    assert (batched.u[1:, :, 1] < 3100.0 - 1.0).all()                # not for the others
    assert batched.ilqr_iterations[0] > batched.ilqr_iterations[1:].max()
    assert 1 in sizes and max(sizes) == 3            # the last iterations ran on one
    for b in range(3):
        sub = None if gp is None else gp.select(torch.tensor([b]))
        single = ADMMiLQR(DriftOCP(BeliefDynamics(residual=sub), ocp_settings)).solve(
            x0[b:b + 1], x_ref[b:b + 1], u_ref[b:b + 1])
        torch.testing.assert_close(batched.u[b], single.u[0], rtol=0, atol=1e-10)
        assert int(batched.iterations[b]) == int(single.iterations[0])


def test_per_scenario_input_bounds_equal_single_solves_in_that_box():
    # The 20 m scenario's drive force bound binds (as in the test above), the 30 m one's
    # steering bound binds, the 45 m one keeps the settings' box.
    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    lo = torch.tensor([[-0.6, -6000.0], [-0.36, -6000.0], [-0.9, -9000.0]])
    hi = torch.tensor([[0.6, 3100.0], [0.6, 8000.0], [0.9, 9000.0]])  # 45 m: cut to settings
    batched = ADMMiLQR().solve(x0, x_ref, u_ref, u_bounds=(lo, hi))
    assert ((batched.u[0, :, 1] - 3100.0).abs() < 1e-9).any()
    assert ((batched.u[1, :, 0] + 0.36).abs() < 1e-9).any()
    assert batched.statuses() == [SolverStatus.CONVERGED] * 3
    for b in range(3):
        box = OCPSettings(u_min=tuple(lo[b].clamp(min=torch.tensor([-0.6, -6000.0])).tolist()),
                          u_max=tuple(hi[b].clamp(max=torch.tensor([0.6, 8000.0])).tolist()))
        single = ADMMiLQR(DriftOCP(settings=box)).solve(x0[b:b + 1], x_ref[b:b + 1],
                                                        u_ref[b:b + 1])
        torch.testing.assert_close(batched.u[b], single.u[0], rtol=0, atol=1e-9)
    with pytest.raises(StateError, match="lower < upper"):
        ADMMiLQR().solve(x0, x_ref, u_ref, u_bounds=(hi, lo))
    with pytest.raises(ShapeError, match=r"\[B, 2\]"):
        ADMMiLQR().solve(x0, x_ref, u_ref, u_bounds=(lo[:2], hi[:2]))
    with pytest.raises(ParameterError, match="u_bounds"):
        ADMMiLQR(settings=ADMMSettings(split="paper")).solve(x0, x_ref, u_ref,
                                                              u_bounds=(lo, hi))


def test_bad_initial_states_raise_clear_errors():
    x0, x_ref, u_ref = scenarios((20.0,))
    solver = ADMMiLQR()
    with pytest.raises(StateError, match="NaN"):
        solver.solve(torch.tensor([[float("nan"), 0.0, 0.0]]), x_ref, u_ref)
    with pytest.raises(StateError, match="speed"):
        solver.solve(torch.tensor([[-1.0, 0.0, 0.0]]), x_ref, u_ref)
    with pytest.raises(ShapeError):
        solver.solve(x0[:, :2], x_ref, u_ref)
    with pytest.raises(ParameterError):
        OCPSettings(u_min=(0.6, 0.0), u_max=(-0.6, 1.0))


class BreakingResidual:
    """Returns NaN for scenario 1 once the yaw rate leaves a band: a model that breaks."""

    def __call__(self, x, u):
        mean = torch.zeros_like(x)
        bad = torch.zeros(x.shape[:-1], dtype=torch.bool)
        bad[1] = True
        mean = torch.where(bad[..., None], torch.full_like(x, float("nan")), mean)
        return mean, torch.zeros_like(x)


def test_a_breaking_scenario_fails_alone_and_never_returns_nan():
    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    res = ADMMiLQR(DriftOCP(BeliefDynamics(residual=BreakingResidual()))).solve(x0, x_ref, u_ref)
    assert res.status[1] == SolverStatus.FAILED
    assert res.status[0] != SolverStatus.FAILED and res.status[2] != SolverStatus.FAILED
    assert torch.isfinite(res.u).all()


def test_mpc_warm_starts_and_swaps_residual():
    x0, x_ref, u_ref = scenarios((25.0, 35.0))
    mpc = MPC()
    first = mpc.step(x0, x_ref, u_ref)
    x1 = mpc.solver.ocp.dynamics.step(first.x[:, 0], first.u[:, 0])[:, :3]
    second = mpc.step(x1, x_ref, u_ref)
    # the shifted warm start helps
    assert second.ilqr_iterations.sum() < first.ilqr_iterations.sum()
    mpc.set_residual(AnalyticResidual(torch.tensor([1.0, 1.0])))
    third = mpc.step(x1, x_ref, u_ref)
    assert isinstance(mpc.residual, AnalyticResidual)
    assert (third.x[:, -1, 3:] > 0).all()
    with pytest.raises(ShapeError, match="batch size"):
        mpc.step(x0[:1], x_ref[:1], u_ref[:1])




def test_mpc_cold_restart_keeps_the_cheaper_of_the_warm_and_the_cold_solution():
    # A warm start from other scenarios' plans (the arcs' order reversed) and a budget of
    # 2 iLQR iterations, so that the warm-started solves stop unconverged: with
    # cold_restart those rows are solved again from the references and each keeps the
    # cheaper solution, the same as the two solves side by side.
    from torchdrift.control.result import SolverStatus

    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    other = torch.tensor([2, 1, 0])
    restarting = MPC(solver_settings=ADMMSettings(ilqr_budget=2, cold_restart=True))
    plain = MPC(solver_settings=ADMMSettings(ilqr_budget=2))
    for mpc in (restarting, plain):
        mpc.step(x0[other], x_ref[other], u_ref[other])     # no warm start: no restart
    warm = plain._warm
    result = restarting.step(x0, x_ref, u_ref)
    from_warm = plain.solver.solve(x0, x_ref, u_ref, warm_start=warm)
    retry = from_warm.status != SolverStatus.CONVERGED
    cold = plain.solver.solve(x0, x_ref, u_ref, active=retry)
    take = retry & (cold.cost < from_warm.cost)
    assert bool(take.any())
    expected = torch.where(take[:, None, None], cold.u, from_warm.u)
    torch.testing.assert_close(result.u, expected, rtol=0, atol=0)
    torch.testing.assert_close(result.cost, torch.where(take, cold.cost, from_warm.cost),
                               rtol=0, atol=0)
    torch.testing.assert_close(restarting._warm.u, torch.where(
        take[:, None, None], cold.warm_start.shifted().u, from_warm.warm_start.shifted().u))

def test_mpc_restart_rows_also_solve_cold_and_keep_the_cheaper_solution():
    # MPC.step's restart: the flagged rows are solved again from the references after
    # their warm-started solve (converged or not, cold_restart off) and each keeps the
    # cheaper solution; the other rows are their warm-started solve's, bit for bit.
    from torchdrift.errors import ShapeError

    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    # the step before followed grip references (no sideslip, no steering, a third of the
    # drive force): a reference switch, whose shifted plan holds the drift at a poorer
    # optimum
    grip = (x0, x_ref * torch.tensor([1.0, 0.0, 1.0]), u_ref * torch.tensor([0.0, 0.3]))
    restarting, plain = MPC(), MPC()
    for mpc in (restarting, plain):
        mpc.step(*grip)
    warm = plain._warm
    flagged = torch.tensor([True, False, True])
    result = restarting.step(x0, x_ref, u_ref, restart=flagged)
    from_warm = plain.solver.solve(x0, x_ref, u_ref, warm_start=warm)
    cold = plain.solver.solve(x0, x_ref, u_ref, active=flagged)
    take = flagged & (cold.cost < from_warm.cost)
    assert bool(take[0])      # the grip turn's plan held row 0 at a poorer optimum
    torch.testing.assert_close(result.u, torch.where(take[:, None, None], cold.u, from_warm.u),
                               rtol=0, atol=0)
    assert bool((result.cost <= from_warm.cost).all())
    with pytest.raises(ShapeError, match="restart must be"):
        restarting.step(x0, x_ref, u_ref, restart=torch.tensor([True, False]))


def test_the_compiled_kernels_exp_is_within_two_ulp_of_numpys():
    # The GP kernels' vectorized exp over the exponents they meet (<= 0, down to the
    # clamp at -700), at 0 and -0, and NaN kept.
    from torchdrift.dynamics import compiled

    g = np.random.default_rng(3)
    x = -np.concatenate([g.uniform(0, 1, 20_000) * s for s in (1e-9, 1e-2, 1, 30, 700)]
                        + [np.array([0.0, -0.0, 1e-300, np.nan])])
    y = x.copy()
    compiled._exp(y, np.empty(len(y), dtype=np.int64))
    ref = np.exp(x)
    finite = ~np.isnan(x)
    assert np.isnan(y[~finite]).all()
    assert (np.abs(y - ref)[finite] <= 2 * np.spacing(ref[finite])).all()
    y = np.array([-705.0, -1e4])
    compiled._exp(y, np.empty(2, dtype=np.int64))
    assert (y == np.exp(-700.0)).all()              # the clamp: a weight of 1e-304


def test_the_compiled_table_follows_an_in_place_change_of_the_dictionary():
    # The compiled table holds a transposed copy of the dictionary: a change of the
    # posterior's Z in place must reach the compiled call as it reaches torch's.
    from torchdrift.dynamics import compiled

    gp = AnalyticGP(2)
    x0, _, u_ref = scenarios((22.0, 38.0))
    x, u = x0[:, None].expand(2, 3, 3).contiguous(), u_ref[:, None].expand(2, 3, 2).contiguous()
    before = compiled.gp_forward(gp, x, u)
    gp.Z.add_(0.3)
    after = compiled.gp_forward(gp, x, u)
    assert not torch.equal(before[0], after[0])
    torch.testing.assert_close(after, gp(x.clone().requires_grad_(True), u), rtol=1e-12,
                               atol=1e-15)


@pytest.mark.parametrize("path", ["compiled", "torch"])
@pytest.mark.parametrize("variant", ["plain", "variance_guard", "guard_and_floor"])
def test_gp_jacobians_and_hessians_in_closed_form_match_autograd(variant, path):
    # The closed forms compiled (float64 on the CPU, no gradient wanted) and in torch (here
    # forced by a gradient on x) against autograd through the posterior's call.
    from torchdrift.dynamics import compiled

    gp = {"plain": AnalyticGP(2), "variance_guard": AnalyticGP(2).guarded(),
          "guard_and_floor": AnalyticGP(2).guarded().with_variance_floor(0.05)}[variant]
    x0, _, u_ref = scenarios((22.0, 38.0))
    g = torch.Generator().manual_seed(5)          # off the dictionary points
    x = x0[:, None] + 0.05 * torch.randn(2, 4, 3, generator=g)
    u = u_ref[:, None] + torch.randn(2, 4, 2, generator=g) * torch.tensor([0.02, 200.0])
    assert compiled.gp_derivatives(gp, x, u, True) is not None
    x_in = x if path == "compiled" else x.clone().requires_grad_(True)
    with torch.enable_grad():
        mean, var, d_mean, d_var = (t.detach() for t in gp.jacobians(x_in, u))
        h_mean, h_var = (t.detach() for t in gp.hessians(x_in, u))
    m2, v2 = gp(x, u)
    torch.testing.assert_close((mean, var), (m2, v2), rtol=1e-12, atol=1e-15)
    # the call compiled against torch's (a gradient wanted on x)
    assert all(t.is_contiguous() for t in compiled.gp_forward(gp, x, u))
    torch.testing.assert_close(gp(x.clone().requires_grad_(True), u), (m2, v2), rtol=1e-12,
                               atol=1e-15)
    assert (var > 0).sum() > var.numel() // 2       # the floor is passed where it is tested
    for b, p, o in ((0, 0, 0), (1, 3, 1), (0, 2, 2)):
        z0 = torch.cat((x, u), -1)[b, p]
        one = gp.select(torch.tensor([b]))
        for k, d1, d2 in ((0, d_mean, h_mean), (1, d_var, h_var)):
            def f(z, k=k, o=o, one=one):
                return one(z[None, None, :3], z[None, None, 3:])[k][0, 0, o]
            grad = torch.autograd.functional.jacobian(f, z0)
            hess = torch.autograd.functional.hessian(f, z0)
            torch.testing.assert_close(d1[b, p, o], grad, rtol=1e-8, atol=1e-12)
            torch.testing.assert_close(d2[b, p, o], hess, rtol=1e-8, atol=1e-12)


def test_weighted_second_derivatives_match_finite_differences():
    # sum_k w_k d2F_k of the belief dynamics (nominal, and with a GP whose Hessians are in
    # closed form) against central differences of w . dF.
    x0, _, u_ref = scenarios((22.0, 38.0))
    g = torch.Generator().manual_seed(6)
    xbar, u = belief(x0)[:, None], u_ref[:, None] + torch.tensor([0.02, 100.0])
    w = torch.randn(2, 1, 6, generator=g)
    for dyn in (BeliefDynamics(), BeliefDynamics(residual=AnalyticGP(2))):
        H = dyn.weighted_hessian(xbar, u, w)                      # [B, 1, 8, 8]
        for ours, alone in zip(dyn.linearize_with_hessian(xbar, u, w),   # the iLQR's call
                               (*dyn.linearize(xbar, u), H)):
            torch.testing.assert_close(ours, alone, rtol=0, atol=0)
        for j, h in ((0, 1e-5), (1, 1e-6), (2, 1e-6), (6, 1e-6), (7, 1e-2)):
            d = torch.zeros(8)
            d[j] = h
            Jp = torch.cat(dyn.linearize(xbar + d[:6], u + d[6:]), -1)
            Jm = torch.cat(dyn.linearize(xbar - d[:6], u - d[6:]), -1)
            fd = (w[..., None] * (Jp - Jm) / (2 * h)).sum(-2)
            torch.testing.assert_close(H[..., j], fd, rtol=1e-4, atol=1e-7)



def test_the_compiled_ddp_term_equals_torchs(monkeypatch):
    # The weighted belief Hessian (nominal, and with a GP's closed-form Hessians) and its
    # masked embedding in zeta = [x; p; u], compiled, against the torch expressions: the
    # same bits, the unflagged scenario's term zero.
    from torchdrift.control import native
    from torchdrift.control.ilqr import embed_hessian
    from torchdrift.dynamics import compiled

    x0, _, u_ref = scenarios((22.0, 38.0))
    g = torch.Generator().manual_seed(7)
    xbar = belief(x0)[:, None].expand(2, 5, 6) + 0.01 * torch.randn(2, 5, 6, generator=g)
    u = u_ref[:, None] + torch.tensor([0.02, 100.0]) * torch.rand(2, 5, 1, generator=g)
    w = torch.randn(2, 5, 6, generator=g)
    mask = torch.tensor([True, False])
    for dyn in (BeliefDynamics(), BeliefDynamics(residual=AnalyticGP(2))):
        fast = dyn.weighted_hessian(xbar, u, w)
        with monkeypatch.context() as patch:
            patch.setattr(compiled, "_weighted_hessian_kernel", None)
            slow = dyn.weighted_hessian(xbar, u, w)
        np.testing.assert_array_equal(fast.numpy(), slow.numpy())
        Czz = native.masked_embedding(fast, 2, mask)
        ref = embed_hessian(fast, 2) * mask.double().reshape(-1, 1, 1, 1)
        np.testing.assert_array_equal(Czz.numpy(), ref.numpy())
        assert Czz[0].abs().max() > 0 and (Czz[1] == 0).all()
    assert native.masked_embedding(fast.float(), 2, mask) is None

class IndefiniteFirstScenario(BeliefDynamics):
    """Belief dynamics whose second-order term makes scenario 0's ``Q_uu`` indefinite."""

    def weighted_hessian(self, x, u, costates, nominal=None, residual=None):
        H = super().weighted_hessian(x, u, costates, nominal, residual)
        H[0, :, -2:, -2:] -= 1e12 * torch.eye(2)
        return H


def test_an_indefinite_ddp_pass_falls_back_to_the_gauss_newton_step():
    from torchdrift.control.ilqr import linearize, lq_backward
    from torchdrift.control.ocp import stage_references
    from torchdrift.control.result import Profile

    x0, x_ref, u_ref = scenarios((22.0, 38.0))
    ocp, dyn = DriftOCP(), IndefiniteFirstScenario()
    N = ocp.horizon
    x_ref, u_ref = stage_references(x_ref, u_ref, N)
    cost = ocp.quadratic_cost(x_ref, u_ref)
    ilqr = ILQR(dyn)
    u = u_ref + torch.tensor([0.01, 50.0])
    x = ilqr.rollout(dyn.step, ocp.initial_belief(x0), u)
    mu = torch.full((2,), 1e-6)
    costates = torch.randn(2, N, 6, generator=torch.Generator().manual_seed(3))
    ddp = torch.tensor([True, True])
    A, Bm, Czz = linearize(dyn, x, u, ddp, costates)
    k_gn, _, _, _, bad_gn, *_ = lq_backward(A, Bm, cost, x, u, mu)
    k_ddp, _, _, _, bad_ddp, *_ = lq_backward(A, Bm, cost, x, u, mu, None, Czz)
    assert bad_ddp.tolist() == [True, False] and not bad_gn.any()   # the case is real
    k, _, _, _, bad, *_ = ilqr.backward(dyn, cost, x, u, mu, Profile(), second_order=ddp,
                                        costates=costates)
    assert not bad.any()
    torch.testing.assert_close(k[0], k_gn[0], rtol=0, atol=0)       # Gauss-Newton there
    torch.testing.assert_close(k[1], k_ddp[1], rtol=0, atol=0)      # DDP elsewhere
    assert (k_ddp[1] - k_gn[1]).abs().max() > 0


@needs_casadi
def test_the_increment_from_the_applied_input_matches_ipopt():
    x0, x_ref, u_ref = scenarios((20.0, 35.0))
    ocp = DriftOCP()
    applied = u_ref + torch.tensor([0.1, -800.0])      # the last applied input, off the ref
    ours = ADMMiLQR(ocp).solve(x0, x_ref, u_ref, u_applied=applied)
    ref = IpoptSolver(ocp).solve(x0, x_ref, u_ref, u_applied=applied)
    assert ours.statuses() == [SolverStatus.CONVERGED] * 2
    assert ((ours.cost - ref.cost) / ref.cost).abs().max() < 1e-6
    free = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    # the first input moves toward the applied one
    assert ((ours.u[:, 0] - applied).abs() < (free.u[:, 0] - applied).abs()).all()
    with pytest.raises(ParameterError, match="split"):
        ADMMiLQR(ocp, ADMMSettings(split="paper")).solve(x0, x_ref, u_ref, u_applied=applied)


def test_mpc_weighs_the_increment_from_its_last_applied_input():
    x0, x_ref, u_ref = scenarios((25.0,))
    mpc = MPC(ocp_settings=OCPSettings(smooth_from_applied=True))
    assert mpc.applied_input is None                       # nothing applied yet
    first = mpc.step(x0, x_ref, u_ref)
    torch.testing.assert_close(mpc.applied_input, first.u[:, 0])
    assert MPC().step(x0, x_ref, u_ref) is not None and MPC().applied_input is None
    mpc.reset()
    assert mpc.applied_input is None


def test_inactive_scenarios_are_skipped_and_the_others_solved_as_alone():
    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0))
    active = torch.tensor([True, False, True])
    res = ADMMiLQR(DriftOCP()).solve(x0, x_ref, u_ref, active=active)
    assert res.statuses() == [SolverStatus.CONVERGED, SolverStatus.SKIPPED,
                              SolverStatus.CONVERGED]
    assert int(res.ilqr_iterations[1]) == 0 and torch.isfinite(res.u).all()
    for b in (0, 2):
        alone = ADMMiLQR(DriftOCP()).solve(x0[b:b + 1], x_ref[b:b + 1], u_ref[b:b + 1])
        torch.testing.assert_close(res.u[b], alone.u[0], rtol=0, atol=1e-10)


def test_skipped_rows_cost_no_work_and_keep_their_warm_start(monkeypatch):
    # A solve with most rows inactive (e.g. a cold restart of the few rows that need one)
    # linearizes and rolls out the active rows only: the same bits as those rows alone,
    # the skipped rows their warm start's plan as it is.
    from torchdrift.control import native

    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0, 25.0))
    solver = ADMMiLQR(DriftOCP())
    warm = solver.solve(x0, x_ref, u_ref).warm_start.shifted()
    rows, real = [], native.lq_backward

    def counted(A, *args, **kwargs):
        rows.append(A.shape[0])
        return real(A, *args, **kwargs)

    monkeypatch.setattr(native, "lq_backward", counted)
    active = torch.tensor([False, True, False, True])
    for start in (None, warm):
        rows.clear()
        res = solver.solve(x0, x_ref, u_ref, warm_start=start, active=active)
        assert rows and max(rows) <= 2
        pick = torch.tensor([1, 3])
        alone = solver.solve(x0[pick], x_ref[pick], u_ref[pick],
                             warm_start=None if start is None else start.select(pick))
        assert torch.equal(res.u[pick], alone.u) and torch.equal(res.cost[pick], alone.cost)
        assert res.statuses()[0] == SolverStatus.SKIPPED and torch.isnan(res.cost[0])
        if start is not None:
            assert torch.equal(res.x[0], start.x[0]) and torch.equal(res.warm_start.K[2],
                                                                     start.K[2])


def test_a_twin_with_the_same_inputs_gets_its_rows_solution_without_a_solve(monkeypatch):
    x0, x_ref, u_ref = scenarios((25.0, 35.0))
    # rows 2 and 3 are twins of 0 and 1; row 2 differs in the last bits (as two rows of a
    # batch may round), row 3 starts 1 cm/s faster: it must be solved
    x = torch.cat((x0, x0[:1] * (1 + 1e-15), x0[1:] + torch.tensor([0.01, 0.0, 0.0])))
    x_ref, u_ref, twins = torch.cat((x_ref, x_ref)), torch.cat((u_ref, u_ref)), \
        torch.tensor([-1, -1, 0, 1])
    solved, real = [], ADMMiLQR.solve

    def counted(self, *args, active=None, **kwargs):
        solved.append(None if active is None else active.tolist())
        return real(self, *args, active=active, **kwargs)

    monkeypatch.setattr(ADMMiLQR, "solve", counted)
    assert not torch.equal(x[2], x[0])
    shared, every = MPC(), MPC()
    for _ in range(2):                       # a cold step, then a warm-started one
        res, ref = shared.step(x, x_ref, u_ref, twins=twins), every.step(x, x_ref, u_ref)
        x = shared.solver.ocp.dynamics.step(res.x[:, 0], res.u[:, 0])[:, :3]
        assert torch.equal(res.u[2], res.u[0]) and torch.equal(res.x[2], res.x[0])
        assert not torch.equal(res.u[3], res.u[1])
        torch.testing.assert_close(res.u, ref.u, rtol=0, atol=1e-10)
        assert res.statuses() == [SolverStatus.CONVERGED] * 4
    assert solved == [[True, True, False, True], None] * 2
    with pytest.raises(ShapeError, match="twins must be"):
        shared.step(x, x_ref, u_ref, twins=torch.tensor([-1, -1, 0, 4]))


def test_mpc_step_names_bad_shapes_and_promotes_dtypes():
    eq = solve_drift_equilibrium(1 / torch.tensor([20.0, 30.0]), DELTA)
    with pytest.raises(ShapeError, match="x_ref must have the batch size B = 2"):
        MPC().step(eq.x, eq.x[:1], eq.u[:1])
    with pytest.raises(ShapeError, match=r"x must be \[B, 3\]"):
        MPC().step(eq.x[0], eq.x[0], eq.u[0])
    with pytest.raises(ShapeError, match="float tensors"):
        MPC().step(eq.x.long(), eq.x, eq.u)
    single = MPC().step(eq.x.float(), eq.x, eq.u)           # float32 state: promoted
    assert single.u.dtype == torch.float64
    torch.testing.assert_close(single.u, MPC().step(eq.x.float().double(), eq.x, eq.u).u)


def test_compiled_kernels_solve_as_the_eager_ones():
    # torch.compile of the rollouts, the Riccati recursion and the Jacobians (ILQRSettings.
    # compile) gives the eager solution, for a GP residual and a binding steering box.
    from torchdrift.control import kernels
    from torchdrift.control.ilqr import ILQRSettings, lq_backward

    # One scenario: a batch compiles each kernel again for every batch-size class (B = 2,
    # then B = 1 where one scenario has left it), ~5 min on a cold cache of a slow 2-core CPU.
    x0, x_ref, u_ref = scenarios((22.0,))
    ocp = DriftOCP(BeliefDynamics(residual=AnalyticGP(1)),
                   OCPSettings(horizon=5, u_min=(-0.6, -6000.0), u_max=(-0.33, 8000.0)))
    eager = ADMMiLQR(ocp).solve(x0, x_ref, u_ref)
    compiled = ADMMiLQR(ocp, ADMMSettings(ilqr=ILQRSettings(compile=True))).solve(
        x0, x_ref, u_ref)
    assert kernels.kernel(lq_backward, True).failed is None   # it ran compiled
    assert compiled.statuses() == eager.statuses() == [SolverStatus.CONVERGED]
    assert (eager.u[..., 0] == -0.33).any()                 # the box binds
    torch.testing.assert_close(compiled.u, eager.u, rtol=1e-7, atol=1e-7)
    torch.testing.assert_close(compiled.cost, eager.cost, rtol=1e-10, atol=0)


def test_a_kernel_that_cannot_compile_runs_eagerly():
    from torchdrift.control.kernels import CompiledKernel

    def no_compiler(graph, example_inputs):
        raise RuntimeError("no C++ compiler on this machine")

    fn = lambda a, b: torch.sin(a) * b + 1  # noqa: E731
    k = CompiledKernel(fn, backend=no_compiler)
    a, b = torch.randn(3), torch.randn(3)
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        out = k(a, b)
    assert torch.equal(out, fn(a, b)) and "no C++ compiler" in k.failed
    assert torch.equal(k(b, a), fn(b, a))                     # stays eager, no new warning


def test_a_compiled_kernel_runs_its_graphs_past_the_wrapper_and_recompiles_where_guards_fail():
    # After the first call the kernel checks dynamo's guards itself and runs the compiled
    # graph directly; an input no graph's guards accept goes through torch.compile's
    # wrapper, which compiles a new graph.
    from torchdrift.control.kernels import CompiledKernel

    def scaled_sine(a, scale=2.0):
        return torch.sin(a) * scale

    k = CompiledKernel(scaled_sine, backend="eager")
    a = torch.randn(3)
    assert torch.equal(k(a), scaled_sine(a))                 # compiles graph 1
    wrapper = k._compiled

    def no_wrapper(*args, **kwargs):
        raise AssertionError("called through the wrapper")

    k._compiled = no_wrapper
    b = torch.randn(3)
    assert torch.equal(k(b), scaled_sine(b))                 # graph 1, past the wrapper
    with pytest.raises(AssertionError, match="through the wrapper"):
        k(b, scale=3.0)                                      # a constant its guards pin
    with pytest.raises(AssertionError, match="through the wrapper"):
        k(torch.randn(2, 3))                                 # another shape
    k._compiled = wrapper
    assert torch.equal(k(b, scale=3.0), scaled_sine(b, 3.0))  # compiles graph 2
    assert len(k._graphs.graphs) == 2
    assert torch.equal(k(b), scaled_sine(b)) and torch.equal(k(a, 3.0), scaled_sine(a, 3.0))
    # Another backend's kernel of the same function: dynamo keeps one cache of graphs for
    # the function, each kernel runs its own backend's only.
    other = CompiledKernel(scaled_sine, backend="aot_eager")
    assert torch.equal(other(b), scaled_sine(b))
    assert len(other._graphs.entries()) == 3 and len(other._graphs.graphs) == 1


def test_a_shrinking_batch_of_nn_modules_compiles_one_dynamic_graph():
    # Scenarios leave the batch as they converge, so a kernel sees many batch sizes, also
    # in the buffers of the GP posterior (an nn.Module, whose buffer shapes dynamo keeps
    # static by default): one graph per size would recompile at every sub-batch, and past
    # the recompile limit the kernel would run eagerly.
    from torch._C._dynamo.eval_frame import _debug_get_cache_entry_list

    from torchdrift.control.kernels import CompiledKernel

    class Weights(torch.nn.Module):
        def __init__(self, B):
            super().__init__()
            self.register_buffer("w", torch.arange(3.0 * B).reshape(B, 3))

    def weigh(module, x):
        return module.w * x

    k = CompiledKernel(weigh, backend="eager")
    for B in (6, 5, 4, 3, 2):
        x = torch.randn(B, 3)
        assert torch.equal(k(Weights(B), x), weigh(Weights(B), x))
    assert len(_debug_get_cache_entry_list(weigh.__code__)) == 2   # B = 6, then any B >= 2


def _circle_preview(radii, e0, chi0=0.0):
    """Path previews of circles of ``radii`` with the cars ``e0`` m left of them."""
    B = len(radii)
    k = (1 / torch.tensor(radii))[:, None].expand(B, 41).contiguous()
    return PathPreview(curvature=k, spacing=torch.ones(B), origin=torch.zeros(B),
                       errors=torch.tensor([[e0, chi0, 0.0]] * B))


def test_path_states_steer_the_prediction_back_to_the_path():
    # At the drift equilibrium but 1.5 m beside a circle, the MPC with path-error weights
    # plans a lateral error below the one it merely predicts with zero weights, and keeps
    # the drift.
    radii = (20.0, 30.0)
    _, x_ref, u_ref = scenarios(radii)
    squared = {}
    for weights in ((0.0, 0.0), (0.2, 1.0)):
        mpc = MPC(ocp_settings=OCPSettings(path_states=True, path_weights=weights))
        res = mpc.step(x_ref, x_ref, u_ref, path=_circle_preview(radii, 1.5))
        assert res.x.shape == (2, 21, 9)
        assert (res.status == SolverStatus.CONVERGED).all()
        # the predicted path errors are the path-error dynamics' rollout of the plan
        torch.testing.assert_close(res.x, mpc.solver.ocp.rollout(res.x[:, 0], res.u))
        squared[weights] = (res.x[:, :, 6] ** 2).sum(1)
        assert (res.x[:, :, 1] < -0.3).all()                     # still drifting
    assert (squared[(0.2, 1.0)] < 0.9 * squared[(0.0, 0.0)]).all()


def test_path_states_need_their_preview_and_are_not_in_ipopt():
    x0, x_ref, u_ref = scenarios((20.0,))
    with pytest.raises(ParameterError, match="path_states"):
        MPC(ocp_settings=OCPSettings(path_states=True)).step(x0, x_ref, u_ref)
    with pytest.raises(ParameterError, match="path_states"):
        MPC().step(x0, x_ref, u_ref, path=_circle_preview((20.0,), 0.0))
    with pytest.raises(ParameterError, match="path-error"):
        IpoptSolver(DriftOCP(settings=OCPSettings(path_states=True)))


def test_a_solve_builds_each_compiled_model_once_and_gives_the_same_bits(monkeypatch):
    # Within a solve the compiled twin of a dynamics object (parameter table, GP rows, path
    # preview) is built once per batch size and reused by every kernel call: the same bits
    # as building it at every call, fewer builds; outside a solve nothing is kept.
    import contextlib

    from torchdrift.control import admm, native
    from torchdrift.dynamics import compiled

    x0, x_ref, u_ref = scenarios((20.0, 30.0, 45.0, 25.0))
    solver = ADMMiLQR(DriftOCP(BeliefDynamics(residual=AnalyticGP(4))))
    builds, calls = [], []
    real_build, real_model = compiled._built_model, compiled.compiled_model

    def counted_model(dynamics, batch, *tensors):
        calls.append((dynamics, batch))
        return real_model(dynamics, batch, *tensors)

    monkeypatch.setattr(compiled, "_built_model", lambda *a: builds.append(a[1]) or real_build(*a))
    for module in (compiled, native):             # the kernels' callers
        monkeypatch.setattr(module, "compiled_model", counted_model)
    reused = solver.solve(x0, x_ref, u_ref)
    distinct = {(id(d), b) for d, b in calls}      # (the dynamics held alive by ``calls``)
    assert compiled._MODELS is None and len(builds) == len(distinct) < len(calls)
    builds.clear()
    calls.clear()
    monkeypatch.setattr(admm, "models_reused", contextlib.nullcontext)
    fresh = solver.solve(x0, x_ref, u_ref)
    assert len(builds) == len(calls) > 0
    for a, b in ((reused.u, fresh.u), (reused.x, fresh.x), (reused.cost, fresh.cost)):
        assert torch.equal(a, b)
    with compiled.models_reused():                # a tensor wanting a gradient: no twin
        dynamics, x = solver.ocp.dynamics, torch.zeros(4, 3, 6)
        assert real_model(dynamics, 4, x) is not None
        assert real_model(dynamics, 4, x.requires_grad_(True)) is None
