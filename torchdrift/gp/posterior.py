"""Closed-form GP posterior for the controller's hot path (paper eqs. 2-3).

From a fitted :class:`~torchdrift.gp.residual.BatchResidualGP` it caches, per scenario
``b`` and output ``d``, the dictionary ``Z [B,3,M,5]``, ``alpha = (K + s^2 I)^-1 y`` and
``K_inv = (K + s^2 I)^-1``. At a test point ``z`` (normalized):

    k_*   = sigma_f^2 exp(-1/2 ||(z - Z) / l||^2)            [B, 3, P, M]
    mean  = k_* alpha,    var = sigma_f^2 - k_* K_inv k_*^T   (latent, no noise)

both scaled back by the target scale. :meth:`GPPosterior.guarded` weighs the mean by
the share of the prior variance the data explain, ``w = 1 - var / sigma_f^2`` (1 at the
data, 0 far from it): where the posterior is unsure the model falls back towards the
nominal one, with no tuning constant. :meth:`GPPosterior.with_variance_floor` reports only
the variance in excess of a share ``tau`` of the prior, ``prior ((s - tau)_+ / (1 - tau))^2``
with ``s = var / prior`` (0 where the data explain the residual, the prior far from them):
the belief cost ``tr(Q Sigma)`` then keeps the plan out of where the GP extrapolates
without pulling it towards where the data happen to be. It is plain torch (differentiable, so the
solver's autograd Jacobians and the equilibrium's Newton steps go through it), a
:class:`~torchdrift.dynamics.belief.Residual`, and exports itself to CasADi for the
IPOPT baseline.
"""

from __future__ import annotations

import numpy as np
import torch

from torchdrift.dynamics.backends import numpy_math, numpy_ready
from torchdrift.dynamics.compiled import GPTable, gp_derivatives, gp_forward
from torchdrift.errors import ParameterError, ShapeError
from torchdrift.gp.compiled_fit import compiled_posterior
from torchdrift.gp.residual import BatchResidualGP, Normalization

_BUFFERS = ("Z", "alpha", "K_inv", "lengthscale", "outputscale", "offset", "scale", "y_scale")


class GPPosterior(torch.nn.Module):
    """Batched residual posterior ``g(x, u) -> (mean, variance)``, ``[B, *T, 3]`` each.

    Build it with :meth:`from_model`; the leading dimension of the inputs is the scenario.
    ``variance_guard``: the mean is weighed by ``1 - var / prior var`` (see :meth:`guarded`).
    ``variance_floor``: the variance reported is the excess over this share of the prior
    (see :meth:`with_variance_floor`; ``None``: the posterior variance).
    ``step_dt``: the length (s) of the nominal step whose residual it is (``None``: not
    known); a model of another step refuses it (see
    :func:`~torchdrift.dynamics.belief.check_residual_step`).
    ``copy``: keep copies of the tensors (``False``: the tensors themselves, made
    contiguous; for tensors of its own, e.g. rows gathered from another posterior).
    """

    def __init__(self, Z, alpha, K_inv, lengthscale, outputscale, normalization: Normalization,
                 variance_guard: bool = False, variance_floor: float | None = None,
                 step_dt: float | None = None, copy: bool = True):
        super().__init__()
        if variance_floor is not None and not 0.0 <= variance_floor < 1.0:
            raise ParameterError(f"variance_floor must be in [0, 1), got {variance_floor!r}")
        self.variance_guard, self.variance_floor = variance_guard, variance_floor
        self.step_dt = step_dt
        values = (Z, alpha, K_inv, lengthscale, outputscale, normalization.offset,
                  normalization.scale, normalization.y_scale)
        for name, value in zip(_BUFFERS, values, strict=True):   # row-major: the compiled
            # calls read them in place (``cholesky_inverse`` returns a transposed layout)
            value = value.detach()
            self.register_buffer(name, value.clone(memory_format=torch.contiguous_format)
                                 if copy else value.contiguous())
        self._numpy_views = None                     # (key, arrays) of :meth:`_arrays`
        self._table = None                 # (views, Z's version, table) of :meth:`compiled_gp`

    @classmethod
    def from_model(cls, model: BatchResidualGP, normalization: Normalization,
                   step_dt: float | None = None) -> GPPosterior:
        """Cache the posterior of a fitted model (in the model's dtype): each GP alone in
        the fit's compiled arithmetic where it applies (a scenario's bits the same in a
        batch as alone, :func:`~torchdrift.gp.compiled_fit.compiled_posterior`), else
        through GPyTorch."""
        Z = model.train_inputs[0].detach()                        # [B, 3, M, 5]
        compiled = compiled_posterior(model)
        if compiled is not None:
            return cls(Z, compiled["alpha"], compiled["K_inv"], compiled["lengthscale"],
                       compiled["outputscale"], normalization, step_dt=step_dt)
        hp = model.hyperparameters()
        y = model.train_targets.detach()                          # [B, 3, M]
        with torch.no_grad():
            K = model.covar_module(Z).to_dense()
            K = K + hp["noise"][..., None, None] * torch.eye(K.shape[-1], dtype=K.dtype,
                                                               device=K.device)
            L = torch.linalg.cholesky(K)
            alpha = torch.cholesky_solve(y.unsqueeze(-1), L).squeeze(-1)
            K_inv = torch.cholesky_inverse(L)
        return cls(Z, alpha, K_inv, hp["lengthscale"], hp["outputscale"], normalization,
                   step_dt=step_dt)

    @property
    def num_scenarios(self) -> int:
        return self.Z.shape[0]

    def _with(self, index=slice(None), y_scale: torch.Tensor | None = None,
              **flags) -> GPPosterior:
        """The posterior of the scenarios ``index``, optionally another target scale and
        other ``variance_guard`` / ``variance_floor``."""
        b = lambda name: getattr(self, name)[index]  # noqa: E731
        flags = {"variance_guard": self.variance_guard,
                 "variance_floor": self.variance_floor, "step_dt": self.step_dt, **flags}
        # rows gathered by a tensor index are copies already (a slice's are views)
        return GPPosterior(b("Z"), b("alpha"), b("K_inv"), b("lengthscale"), b("outputscale"),
                           Normalization(b("offset"), b("scale"),
                                         b("y_scale") if y_scale is None else y_scale),
                           **flags, copy=not isinstance(index, torch.Tensor))

    def select(self, index: torch.Tensor) -> GPPosterior:
        """The posterior of the scenarios ``index`` (``[K]`` long or ``[B]`` bool)."""
        return self._with(index)

    def masked(self, enabled: torch.Tensor) -> GPPosterior:
        """This posterior switched off (mean and variance 0) where ``enabled [B]`` is False
        (its target scale is zeroed; for exports such as :meth:`casadi_export`)."""
        return self._with(y_scale=torch.where(enabled[:, None], self.y_scale,
                                              torch.zeros_like(self.y_scale)))

    def guarded(self) -> GPPosterior:
        """This posterior with the variance guard: mean ``w * mean``, ``w = 1 - var / prior``
        (``prior = sigma_f^2`` in physical units), the variance unchanged."""
        return self._with(variance_guard=True)

    def with_variance_floor(self, share: float | None) -> GPPosterior:
        """This posterior reporting the variance in excess of ``share`` of the prior:
        ``prior h(var / prior)``, ``h(s) = ((s - share)_+ / (1 - share))^2`` (``None``: the
        posterior variance). The mean is unchanged (also under the guard)."""
        return self._with(variance_floor=share)

    def _floor(self, var, b: dict, xp=torch):
        """``h`` of the module docstring at ``var [*lead, 3]``: the reported variance and its
        first and second derivatives with respect to ``var`` (``b``: :meth:`_arrays`; ``xp``:
        their namespace, torch or :data:`~torchdrift.dynamics.backends.numpy_math`)."""
        tau = self.variance_floor
        w, inv_prior = self._weight(var, b, xp)
        excess = xp.clamp(1 - w - tau, min=0.0) / (1 - tau)                # (s - tau)_+ / ..
        d1 = 2 * excess / (1 - tau)
        d2 = xp.where(excess > 0, 2 * inv_prior / (1 - tau) ** 2, xp.zeros_like(var))
        return excess**2 / inv_prior, d1, d2

    def _weight(self, var, b: dict, xp=torch):
        """Guard weight ``w [*lead, 3]`` and ``1 / prior`` for the physical variance."""
        prior = b["outputscale"] * b["y_scale"] ** 2                             # [B, 3]
        inv_prior = (1 / prior).reshape(prior.shape[0], *([1] * (var.ndim - 2)), 3)
        return xp.clamp(1 - var * inv_prior, 0.0, 1.0), inv_prior

    def _arrays(self, like) -> dict:
        """The cached tensors in ``like``'s dtype and device, or as NumPy arrays of its dtype
        where ``like`` is one (views of the buffers, kept while the buffers are the same
        objects: an in-place update shows through them)."""
        buffers = self._buffers
        if not isinstance(like, np.ndarray):
            return {n: buffers[n].to(like) for n in _BUFFERS}
        key = (like.dtype, *(id(buffers[n]) for n in _BUFFERS))
        if self._numpy_views is not None and self._numpy_views[0] == key:
            return self._numpy_views[1]
        views = {n: buffers[n].numpy() for n in _BUFFERS}
        if any(v.dtype != like.dtype for v in views.values()):
            return {n: v.astype(like.dtype) for n, v in views.items()}    # copies: not kept
        self._numpy_views = (key, views)
        return views

    @property
    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The tensors a call reads (see :class:`~torchdrift.dynamics.belief.Residual`)."""
        return tuple(self._buffers[n] for n in _BUFFERS)

    def compiled_gp(self) -> GPTable | None:
        """This posterior as compiled rollouts read it (row ``b``: scenario ``b``), or
        ``None`` unless its buffers are ``float64`` CPU tensors (see
        :mod:`torchdrift.dynamics.compiled`)."""
        if self.Z.dtype != torch.float64 or not numpy_ready(*self.tensors):
            return None
        views = self._arrays(np.empty(0))
        version = self.Z._version                # the dictionary's transpose is a copy
        if self._table is not None and self._table[0] is views and self._table[1] == version:
            return self._table[2]
        B = self.num_scenarios
        floor = np.nan if self.variance_floor is None else float(self.variance_floor)
        arrays = [np.ascontiguousarray(views[n]) for n in _BUFFERS]
        transposed = np.ascontiguousarray(arrays[0].swapaxes(-1, -2))      # [B, 3, 5, M]
        table = GPTable(transposed, *arrays[1:], source=np.arange(B, dtype=np.int64),
                        weight=np.ones(B), guard=bool(self.variance_guard), floor=floor)
        if all(a is views[n] for a, n in zip(arrays, _BUFFERS, strict=True)):
            self._table = (views, version, table)     # views of the buffers: kept
        return table

    def input_support(self, margin: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Per scenario the range ``lo, hi [B, 5]`` of the dictionary's inputs ``[x; u]``
        (physical units), widened on each side by ``margin`` of the data's standard
        deviations (the input normalization's scale)."""
        z = self.Z.flatten(1, 2)                                          # [B, 3M, 5]
        widen = margin * self.scale
        lo = z.amin(1) * self.scale + self.offset - widen
        hi = z.amax(1) * self.scale + self.offset + widen
        return lo, hi

    def expand(self, num_scenarios: int) -> GPPosterior:
        """A one-scenario posterior repeated for ``num_scenarios`` scenarios."""
        if self.num_scenarios != 1:
            raise ShapeError(f"expand needs a one-scenario posterior, this one has "
                             f"{self.num_scenarios}")
        return self.select(torch.zeros(num_scenarios, dtype=torch.long, device=self.Z.device))

    def correlation(self, x1: torch.Tensor, u1: torch.Tensor, x2: torch.Tensor,
                    u2: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """``[R, 3]`` kernel correlation ``k(z1, z2) / sigma_f^2`` of each output between the
        inputs ``[x1; u1]`` and ``[x2; u2]`` (``[R, 3]``, ``[R, 2]`` each), row ``i`` under
        scenario ``index[i]``'s normalization and lengthscales (default: row ``i``'s): 1
        where they coincide, towards 0 as they lie more lengthscales apart."""
        index = torch.arange(len(x1), device=x1.device) if index is None else index
        scale, ls = self.scale[index], self.lengthscale[index]              # [R, 5], [R, 3, 5]
        dz = (torch.cat((x1, u1), -1) - torch.cat((x2, u2), -1)) / scale      # [R, 5]
        return torch.exp(-0.5 * ((dz[:, None, :] / ls) ** 2).sum(-1))

    def _kernel(self, x, u, b: dict, xp=torch):
        """Normalized inputs ``z [B,1,P,5]``, ``k_* [B,3,P,M]``, and the leading shape (``b``:
        :meth:`_arrays` of ``x``; ``xp``: their namespace, torch or NumPy's)."""
        lead = x.shape[:-1]
        B = lead[0]
        z = Normalization(b["offset"], b["scale"], b["y_scale"]).inputs(xp.concat((x, u), -1))
        z = z.reshape(B, 1, -1, 5)                                 # [B, 1, P, 5]
        ls = b["lengthscale"][:, :, None, :]                       # [B, 3, 1, 5]
        zs, Zs = z / ls, b["Z"] / ls                               # [B, 3, P, 5], [B, 3, M, 5]
        # ||a - b||^2 = |a|^2 + |b|^2 - 2 a.b: no [B, 3, P, M, 5] intermediate
        d2 = xp.clamp((zs * zs).sum(-1)[..., None] + (Zs * Zs).sum(-1)[..., None, :]
                      - 2 * zs @ Zs.swapaxes(-1, -2), min=0.0)     # [B, 3, P, M]
        sf2 = b["outputscale"][:, :, None, None]
        return z, sf2 * xp.exp(-0.5 * d2), lead

    @staticmethod
    def _physical(t, lead, power: int, b: dict):
        """``[B, 3, P, *E]`` normalized outputs -> ``[*lead, 3, *E]`` physical units."""
        ys = b["y_scale"][:, :, None] ** power                       # [B, 3, 1]
        t = t * ys.reshape(*ys.shape, *([1] * (t.ndim - 3)))
        return t.swapaxes(1, 2).reshape(*lead, 3, *t.shape[3:])

    def forward(self, x: torch.Tensor, u: torch.Tensor):
        """Mean and variance ``[B, *T, 3]`` of the residual at ``x [B,*T,3]``, ``u [B,*T,2]``
        (compiled for ``float64`` CPU tensors that want no gradient:
        :func:`torchdrift.dynamics.compiled.gp_forward`)."""
        fast = gp_forward(self, x, u)
        return self._forward(x, u, torch) if fast is None else fast

    def forward_numpy(self, x: np.ndarray, u: np.ndarray):
        """:meth:`forward` on NumPy arrays (the solver's NumPy rollouts, see
        :mod:`torchdrift.dynamics.backends`)."""
        return self._forward(x, u, numpy_math)

    def _forward(self, x, u, xp):
        b = self._arrays(x)
        _, k, lead = self._kernel(x, u, b, xp)
        mean = (k @ b["alpha"][..., None])[..., 0]                 # [B, 3, P]
        var = b["outputscale"][..., None] - ((k @ b["K_inv"]) * k).sum(-1)
        mean = self._physical(mean, lead, 1, b)
        var = self._physical(xp.clamp(var, min=0.0), lead, 2, b)
        if self.variance_guard:
            mean = mean * self._weight(var, b, xp)[0]
        if self.variance_floor is not None:
            var = self._floor(var, b, xp)[0]
        return mean, var

    def jacobians(self, x: torch.Tensor, u: torch.Tensor):
        """Mean, variance ``[B, *T, 3]`` and their Jacobians ``[B, *T, 3, 5]`` w.r.t. ``[x; u]``.

        Closed form: ``dk_m/dz = -k_m (z - Z_m) / l^2``, so with ``c = k * alpha`` and
        ``v = k * (k K_inv)`` (``[.., M]``) ``d mean/dz = -(sum(c) z - c Z) / l^2`` and
        ``d var/dz = 2 (sum(v) z - v Z) / l^2``; then the chain rule through the
        normalization. Where the variance is clamped at 0 its Jacobian is 0. With the
        variance guard, ``d(w mean) = w d mean - mean d var / prior``; with the variance
        floor, ``d h(var) = h' d var``. Compiled (numba, the same closed forms point by
        point) for ``float64`` CPU tensors that want no gradient
        (:func:`torchdrift.dynamics.compiled.gp_derivatives`).
        """
        fast = gp_derivatives(self, x, u, second_order=False)
        if fast is not None:
            return fast[:4]
        b = self._arrays(x)
        mean, var, d_mean, d_var = self._jacobians(x, u, b)
        if self.variance_guard:
            w, inv_prior = self._weight(var, b)
            d_mean = w[..., None] * d_mean - (mean * inv_prior)[..., None] * d_var
            mean = w * mean
        if self.variance_floor is not None:
            var, d1, _ = self._floor(var, b)
            d_var = d1[..., None] * d_var
        return mean, var, d_mean, d_var

    def _jacobians(self, x: torch.Tensor, u: torch.Tensor, b: dict):
        z, k, lead = self._kernel(x, u, b)
        Z, inv_l2 = b["Z"], b["lengthscale"][:, :, None, :] ** -2
        c = k * b["alpha"][:, :, None, :]                           # [B, 3, P, M]
        v = (k @ b["K_inv"]) * k
        mean = c.sum(-1)
        var = b["outputscale"][..., None] - v.sum(-1)
        d_mean = -(mean[..., None] * z - c @ Z) * inv_l2            # [B, 3, P, 5]
        d_var = 2 * (v.sum(-1, keepdim=True) * z - v @ Z) * inv_l2
        d_var = torch.where((var > 0)[..., None], d_var, torch.zeros_like(d_var))
        in_scale = b["scale"][:, None, None, :]                     # dz/d[x;u] = 1/scale
        return (self._physical(mean, lead, 1, b),
                self._physical(var.clamp(min=0.0), lead, 2, b),
                self._physical(d_mean / in_scale, lead, 1, b),
                self._physical(d_var / in_scale, lead, 2, b))

    def derivatives(self, x: torch.Tensor, u: torch.Tensor, rows: torch.Tensor | None = None):
        """:meth:`jacobians` and :meth:`hessians` together: ``(mean, var, d_mean, d_var,
        H_mean, H_var)``, from one compiled call where they are compiled (the second-order
        kernel computes the first-order terms on the way: a DDP linearization asked for them
        twice). ``rows``: optional ``[B]`` bool, the scenarios whose Hessians are wanted
        (the others' may come back zero)."""
        fast = gp_derivatives(self, x, u, second_order=True, rows=rows)
        if fast is not None:
            return fast
        return (*self.jacobians(x, u), *self.hessians(x, u))

    def hessians(self, x: torch.Tensor, u: torch.Tensor):
        """Second derivatives ``[B, *T, 3, 5, 5]`` of the mean and the variance w.r.t. ``[x; u]``.

        Closed form: with ``r_m = (z - Z_m) / l^2`` and ``d2k_m = k_m (r_m r_m^T - diag(1/l^2))``,
        ``d2 mean = sum_m alpha_m d2k_m`` and ``d2 var = -2 (G^T K_inv G + sum_m v_m d2k_m)``,
        ``G = [k_m r_m]``, ``v = K_inv k``; then the normalization's chain rule. Where the
        variance is clamped at 0 its Hessian is 0. With the variance guard,
        ``H(w mean) = w H mean - (d mean d var^T + d var d mean^T + mean H var) / prior``;
        with the variance floor, ``H h(var) = h' H var + h'' d var d var^T``. Compiled
        where :meth:`jacobians` is.
        """
        fast = gp_derivatives(self, x, u, second_order=True)
        if fast is not None:
            return fast[4:]
        b = self._arrays(x)
        H_mean, H_var = self._hessians(x, u, b)
        if not self.variance_guard and self.variance_floor is None:
            return H_mean, H_var
        mean, var, d_mean, d_var = self._jacobians(x, u, b)
        if self.variance_guard:
            w, inv_prior = self._weight(var, b)
            outer = d_mean[..., :, None] * d_var[..., None, :]
            H_mean = (w[..., None, None] * H_mean
                      - inv_prior[..., None, None] * (outer + outer.transpose(-1, -2)
                                                      + mean[..., None, None] * H_var))
        if self.variance_floor is not None:
            _, d1, d2 = self._floor(var, b)
            H_var = (d1[..., None, None] * H_var
                     + d2[..., None, None] * d_var[..., :, None] * d_var[..., None, :])
        return H_mean, H_var

    def _hessians(self, x: torch.Tensor, u: torch.Tensor, b: dict):
        z, k, lead = self._kernel(x, u, b)
        inv_l2 = b["lengthscale"][:, :, None, :] ** -2                       # [B, 3, 1, 5]
        R = (z[..., None, :] - b["Z"][:, :, None]) * inv_l2[..., None, :]    # [B,3,P,M,5]
        diag = torch.diag_embed(inv_l2)                                       # [B, 3, 1, 5, 5]

        def weighted(c):                 # sum_m c_m (r_m r_m^T - diag(1/l^2))
            return (c[..., None] * R).transpose(-1, -2) @ R - c.sum(-1)[..., None, None] * diag

        v = k @ b["K_inv"]
        var = b["outputscale"][..., None] - (v * k).sum(-1)
        G = k[..., None] * R
        H_mean = weighted(k * b["alpha"][:, :, None, :])
        H_var = -2 * (G.transpose(-1, -2) @ (b["K_inv"][:, :, None] @ G) + weighted(v * k))
        H_var = torch.where((var > 0)[..., None, None], H_var, torch.zeros_like(H_var))
        s = b["scale"][:, None, None, :]
        s2 = s[..., :, None] * s[..., None, :]                               # [B, 1, 1, 5, 5]
        return self._physical(H_mean / s2, lead, 1, b), self._physical(H_var / s2, lead, 2, b)

    def casadi_export(self):
        """CasADi function ``g(x, u, theta) -> (mean, var)`` and per-scenario ``theta [B, n]``.

        ``theta`` packs ``Z, alpha, K_inv, lengthscale, outputscale`` and the normalization.
        """
        import casadi as ca

        _, D, M, nz = self.Z.shape
        sizes = [D * M * nz, D * M, D * M * M, D * nz, D, nz, nz, D]
        x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
        theta = ca.SX.sym("theta", sum(sizes))
        parts, i = [], 0
        for n in sizes:
            parts.append(theta[i:i + n])
            i += n
        Zs, alpha, K_inv, ls, sf2, offset, scale, ys = parts
        z = (ca.vertcat(x, u) - offset) / scale
        means, variances = [], []
        for d in range(D):
            Zd = ca.reshape(Zs[d * M * nz:(d + 1) * M * nz], nz, M)      # column per point
            diff = (ca.repmat(z, 1, M) - Zd) / ca.repmat(ls[d * nz:(d + 1) * nz], 1, M)
            k = sf2[d] * ca.exp(-0.5 * ca.sum1(diff**2))                   # 1 x M
            Kd = ca.reshape(K_inv[d * M * M:(d + 1) * M * M], M, M)
            latent_var = ca.fmax(sf2[d] - ca.mtimes(ca.mtimes(k, Kd), k.T), 0)
            weight = 1 - latent_var / sf2[d] if self.variance_guard else 1
            means.append(weight * ys[d] * ca.mtimes(k, alpha[d * M:(d + 1) * M]))
            if self.variance_floor is not None:       # prior h(latent_var / sf2)
                tau = self.variance_floor
                latent_var = sf2[d] * (ca.fmax(latent_var / sf2[d] - tau, 0) / (1 - tau)) ** 2
            variances.append(ys[d] ** 2 * latent_var)
        fn = ca.Function("gp_residual", [x, u, theta],
                         [ca.vertcat(*means), ca.vertcat(*variances)])
        B = self.num_scenarios
        packed = torch.cat([
            self.Z.reshape(B, -1),          # row-major [3, M, 5] = column-major [5, M] per d
            self.alpha.reshape(B, -1), self.K_inv.transpose(-1, -2).reshape(B, -1),
            self.lengthscale.reshape(B, -1), self.outputscale.reshape(B, -1),
            self.offset, self.scale, self.y_scale],
            dim=1)
        return fn, packed.detach().numpy()
