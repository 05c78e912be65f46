"""The hyperparameter fit of a :class:`~torchdrift.gp.residual.BatchResidualGP` in one
compiled call.

The trainer fits by Adam on GPyTorch's exact marginal likelihood. Every iteration of that
loop is ~60 small GPyTorch / linear_operator ops forward and backward, ~2 ms of dispatch
for a handful of ``50 x 50`` matrices; a lap end of one scenario (3 outputs x 2 starts x
120 iterations) cost ~0.45 s of it, a fifth of a 64-scenario sweep's six laps.
:func:`compiled_fit` runs the same loop in numba, per GP (scenario, output), ~80 us an
iteration (a lap end's refit 0.07-0.10 s in all):

- the same parameters: GPyTorch's raw ``lengthscale [5]``, ``outputscale`` and ``noise``
  through the model's own constraints (``lower + softplus(raw)``, or ``lower + (upper -
  lower) sigmoid(raw)`` for an interval, torch's softplus threshold of 20 included),
- the same loss: ``-log N(y | 0, sigma_f^2 E + sigma_n^2 I) / M`` (GPyTorch's
  ``ExactMarginalLogLikelihood``), its gradient in closed form,
  ``d/d theta = 1/2 tr((K^-1 - alpha alpha^T) dK/d theta) / M`` with ``alpha = K^-1 y``,
- the same optimizer: ``torch.optim.Adam``'s update, step by step.

The result equals the GPyTorch loop's to roundoff (measured: hyperparameters within
1e-13 after 120 iterations; the test holds them to 1e-10 after 60). It does not apply
(``False``, the model untouched, and the caller runs the GPyTorch loop) without numba, for
tensors other than ``float64`` on the CPU, for a constraint it does not know, or where a
Cholesky factorization fails (GPyTorch would add jitter; the torch path does exactly that).

:func:`compiled_posterior` evaluates the same arithmetic once at the fitted parameters, GP
by GP: the posterior's buffers and the loss that picks a start, the same bits for a
scenario in a batch of any size as alone.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from gpytorch.constraints import GreaterThan, Interval

from torchdrift.dynamics.backends import numpy_ready, run_kernel

try:
    import numba
except ImportError:                                   # pragma: no cover - numba is a dependency
    numba = None

_SOFTPLUS_THRESHOLD = 20.0        # torch.nn.functional.softplus: linear above it


def compiled_fit(model, iterations: int, learning_rate: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> bool:
    """Fit ``model``'s hyperparameters by ``iterations`` steps of Adam (``learning_rate``,
    ``betas``, ``eps``: ``torch.optim.Adam``'s) on the exact marginal likelihood of its
    training data, in place, every GP of the batch from its current parameters.

    Args:
        model: A :class:`~torchdrift.gp.residual.BatchResidualGP` (``[S, 3]`` GPs on
            inputs ``[S, 3, M, 5]``).

    Returns:
        Whether it ran; ``False`` (nothing changed) where it does not apply, see the
        module docstring.
    """
    packed = _packed(model)
    if packed is None:
        return False
    raw, x, y, theta, bounds = packed
    ok = run_kernel(_fit_kernel, x, y, theta, bounds, int(iterations), float(learning_rate),
                    float(betas[0]), float(betas[1]), float(eps))
    if ok is None or not ok:
        return False
    fitted = torch.from_numpy(theta)
    D = theta.shape[-1] - 2
    with torch.no_grad():
        raw[0].copy_(fitted[..., :D].reshape(raw[0].shape))
        raw[1].copy_(fitted[..., D].reshape(raw[1].shape))
        raw[2].copy_(fitted[..., D + 1].reshape(raw[2].shape))
    return True


def compiled_posterior(model) -> dict[str, torch.Tensor] | None:
    """Per GP of ``model`` at its current hyperparameters, by the fit's own arithmetic:
    ``lengthscale [S, P, D]``, ``outputscale [S, P]``, ``alpha = K^-1 y [S, P, M]``,
    ``K_inv [S, P, M, M]`` and the loss ``neg_mll [S, P]`` (GPyTorch's ``-mll / M``).

    Each GP is computed alone, so a scenario's values are the same bits in a batch of any
    size as alone: torch's batched ``sigmoid`` and ``softplus`` (GPyTorch's constraint
    transforms) give other last bits at other positions in a tensor (SIMD body and
    scalar tail), which made a scenario's GP arm in a sweep part from its single run.
    ``None`` where :func:`compiled_fit` does not apply or a factorization fails.
    """
    packed = _packed(model)
    if packed is None:
        return None
    _, x, y, theta, bounds = packed
    S, P, M = y.shape
    D = theta.shape[-1] - 2
    out = {"lengthscale": np.empty((S, P, D)), "outputscale": np.empty((S, P)),
           "alpha": np.empty((S, P, M)), "K_inv": np.empty((S, P, M, M)),
           "neg_mll": np.empty((S, P))}
    ok = run_kernel(_posterior_kernel, x, y, theta, bounds, out["lengthscale"],
                    out["outputscale"], out["alpha"], out["K_inv"], out["neg_mll"])
    if ok is None or not ok:
        return None
    return {k: torch.from_numpy(v) for k, v in out.items()}


def _packed(model):
    """``(raw parameters, x [S, M, D], y [S, P, M], theta [S, P, D + 2], bounds [3, 2])``
    of ``model`` for the kernels, or ``None`` where they do not apply."""
    kernel = model.covar_module.base_kernel
    raw = (kernel.raw_lengthscale, model.covar_module.raw_outputscale,
           model.likelihood.noise_covar.raw_noise)
    inputs, targets = model.train_inputs[0], model.train_targets
    bounds = [_bounds(c) for c in (kernel.raw_lengthscale_constraint,
                                   model.covar_module.raw_outputscale_constraint,
                                   model.likelihood.noise_covar.raw_noise_constraint)]
    tensors = (*raw, inputs, targets)
    if (_fit_kernel is None or None in bounds
            or any(t.dtype != torch.float64 for t in tensors)
            or not numpy_ready(*(t.detach() for t in tensors))):
        return None
    S, P = targets.shape[:2]
    theta = np.ascontiguousarray(np.concatenate(
        [raw[0].detach().numpy().reshape(S, P, -1), raw[1].detach().numpy().reshape(S, P, 1),
         raw[2].detach().numpy().reshape(S, P, 1)], -1))                 # [S, P, D + 2]
    return (raw, np.ascontiguousarray(inputs.detach().numpy()[:, 0]),
            np.ascontiguousarray(targets.detach().numpy()), theta,
            np.array(bounds, dtype=np.float64))


def _bounds(constraint) -> tuple[float, float] | None:
    """``(lower, upper)`` of a scalar GPyTorch constraint whose transform the kernel knows
    (``upper = inf``: ``lower + softplus``; finite: ``lower + (upper - lower) sigmoid``);
    ``None`` for any other."""
    if constraint is None or not constraint.enforced:
        return None
    lower, upper = constraint.lower_bound, constraint.upper_bound
    if lower.numel() != 1 or upper.numel() != 1:
        return None
    lower, upper = float(lower), float(upper)
    transform = constraint._transform
    softplus = (isinstance(constraint, GreaterThan) and upper == math.inf
                and isinstance(transform, torch.nn.Softplus) and transform.beta == 1.0
                and transform.threshold == _SOFTPLUS_THRESHOLD)
    sigmoid = type(constraint) is Interval and transform is torch.sigmoid
    return (lower, upper) if softplus or sigmoid else None


def _constrained(r, lower, upper):
    """``(value, d value / d r)`` of the raw parameter ``r`` (see :func:`_bounds`)."""
    if upper == np.inf:
        if r > _SOFTPLUS_THRESHOLD:
            return lower + r, 1.0
        return lower + math.log1p(math.exp(r)), 1.0 / (1.0 + math.exp(-r))
    s = 1.0 / (1.0 + math.exp(-r))
    return lower + (upper - lower) * s, (upper - lower) * s * (1.0 - s)


def _neg_mll_gradient(x, y, theta, bounds, grad, work, alpha):
    """The loss ``-log N(y | 0, K) / M`` of one GP (inputs ``x [M, D]``, targets ``y [M]``,
    raw parameters ``theta [D + 2]``) and its gradient in ``theta`` (into ``grad``); ``work``
    holds four ``[M, M]`` scratch matrices (``work[2]``: the lower triangle of ``K^-1``
    after the call), ``alpha [M]`` gets ``K^-1 y``. Returns ``nan`` where ``K`` is not
    positive definite."""
    M, D = x.shape
    E, L, Kinv, U = work[0], work[1], work[2], work[3]
    ls, dls = np.empty(D), np.empty(D)
    for d in range(D):
        ls[d], dls[d] = _constrained(theta[d], bounds[0, 0], bounds[0, 1])
    scale, dscale = _constrained(theta[D], bounds[1, 0], bounds[1, 1])
    noise, dnoise = _constrained(theta[D + 1], bounds[2, 0], bounds[2, 1])
    xs = x / ls                                      # GPyTorch's scaled inputs
    for i in range(M):                               # E (unit-scale kernel), K into L
        E[i, i] = 1.0
        L[i, i] = scale + noise
        for j in range(i):
            s = 0.0
            for d in range(D):
                s += (xs[i, d] - xs[j, d]) ** 2
            E[i, j] = E[j, i] = math.exp(-0.5 * s)
            L[i, j] = scale * E[i, j]
    for i in range(M):                               # Cholesky K = L L^T, by rows
        for j in range(i + 1):
            s = L[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:
                    return np.nan
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    U[:] = 0.0                                       # U = L^-T (upper), row j = column j of L^-1
    for j in range(M):
        U[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, M):
            s = 0.0
            for k in range(j, i):
                s -= L[i, k] * U[j, k]
            U[j, i] = s / L[i, i]
    w = np.empty(M)                                  # w = L^-1 y (forward substitution)
    for i in range(M):
        s = y[i]
        for k in range(i):
            s -= L[i, k] * w[k]
        w[i] = s / L[i, i]
    for i in range(M):                               # alpha = L^-T w, Kinv = L^-T L^-1
        s = 0.0
        for k in range(i, M):
            s += U[i, k] * w[k]
        alpha[i] = s
        for j in range(i + 1):
            s = 0.0
            for k in range(i, M):
                s += U[i, k] * U[j, k]
            Kinv[i, j] = s
    quad, logdet = 0.0, 0.0
    for i in range(M):
        quad += w[i] * w[i]
        logdet += 2.0 * math.log(L[i, i])
    g_scale, g_noise = 0.0, 0.0
    g_ls = np.zeros(D)
    for i in range(M):                               # 1/2 tr(W dK), W = Kinv - alpha alpha^T
        g_noise += 0.5 * (Kinv[i, i] - alpha[i] * alpha[i])
        g_scale += 0.5 * (Kinv[i, i] - alpha[i] * alpha[i])
        for j in range(i):                           # both triangles: the factor 1/2 cancels
            wij = (Kinv[i, j] - alpha[i] * alpha[j]) * E[i, j]
            g_scale += wij
            for d in range(D):
                g_ls[d] += wij * (xs[i, d] - xs[j, d]) ** 2
    for d in range(D):                               # dK/d ls_d = K (x_d - x_d')^2 / ls_d^3
        grad[d] = g_ls[d] * scale / ls[d] * dls[d] / M
    grad[D] = g_scale * dscale / M
    grad[D + 1] = g_noise * dnoise / M
    return 0.5 * (quad + logdet + M * math.log(2.0 * math.pi)) / M


def _fit_stream(x, y, theta, bounds, iterations, lr, beta1, beta2, eps):
    """The kernel of :func:`compiled_fit`: inputs ``x [S, M, D]``, targets ``y [S, P, M]``,
    raw parameters ``theta [S, P, D + 2]`` (updated in place), ``bounds [3, 2]``; Adam as
    ``torch.optim.Adam`` writes it. Returns False (``theta`` then partly updated) where a
    Cholesky factorization fails."""
    S, P, M = y.shape
    n = theta.shape[-1]
    work, alpha = np.empty((4, M, M)), np.empty(M)
    grad, m1, m2 = np.empty(n), np.empty(n), np.empty(n)
    for s in range(S):
        for p in range(P):
            m1[:] = 0.0
            m2[:] = 0.0
            for t in range(1, iterations + 1):
                loss = _neg_mll_gradient(x[s], y[s, p], theta[s, p], bounds, grad, work,
                                         alpha)
                if not math.isfinite(loss):
                    return False
                step_size = lr / (1.0 - beta1 ** t)
                root2 = math.sqrt(1.0 - beta2 ** t)
                for k in range(n):
                    m1[k] += (1.0 - beta1) * (grad[k] - m1[k])          # torch's lerp
                    m2[k] = m2[k] * beta2 + (1.0 - beta2) * grad[k] * grad[k]
                    theta[s, p, k] -= step_size * m1[k] / (math.sqrt(m2[k]) / root2 + eps)
    return True


def _posterior_stream(x, y, theta, bounds, lengthscale, outputscale, alpha, K_inv, loss):
    """The kernel of :func:`compiled_posterior` (shapes there; outputs written in place).
    Returns False where a Cholesky factorization fails."""
    S, P, M = y.shape
    D = x.shape[-1]
    work = np.empty((4, M, M))
    grad = np.empty(D + 2)
    for s in range(S):
        for p in range(P):
            loss[s, p] = _neg_mll_gradient(x[s], y[s, p], theta[s, p], bounds, grad, work,
                                           alpha[s, p])
            if not math.isfinite(loss[s, p]):
                return False
            for d in range(D):
                lengthscale[s, p, d] = _constrained(theta[s, p, d], bounds[0, 0],
                                                    bounds[0, 1])[0]
            outputscale[s, p] = _constrained(theta[s, p, D], bounds[1, 0], bounds[1, 1])[0]
            for i in range(M):                       # K^-1 from its lower triangle
                for j in range(i + 1):
                    K_inv[s, p, i, j] = K_inv[s, p, j, i] = work[2, i, j]
    return True


if numba is not None:
    _jit = numba.njit(cache=True, error_model="numpy")
    _constrained = _jit(_constrained)
    _neg_mll_gradient = _jit(_neg_mll_gradient)
    _fit_kernel = _jit(_fit_stream)
    _posterior_kernel = _jit(_posterior_stream)
else:                                                  # pragma: no cover
    _fit_kernel = _posterior_kernel = None
