"""GPyTorch residual model: 3 independent exact GPs per scenario (paper eqs. 1-6, 19-21).

Training inputs ``z = [x; u]`` (5-dim), targets ``y = x_{i+1} - f_n(x_i, u_i)`` (3-dim).
Inputs are normalized by a fixed affine map, targets by a per-output scale. Each of the
``B x 3`` GPs has its own squared-exponential ARD kernel, output scale and noise,

    k(z, z') = sigma_f^2 exp(-1/2 (z - z')^T Lambda^-1 (z - z')),

and all are one GPyTorch ``ExactGP`` with ``batch_shape = [B, 3]``; the three output
GPs of a scenario share its dictionary inputs. Hyperparameters maximize the exact
marginal likelihood.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import gpytorch
import torch

from torchdrift.errors import ShapeError

INPUT_DIM = 5
OUTPUT_DIM = 3
MIN_LENGTHSCALE = 1e-3      # lower end of a bounded lengthscale (normalized units)


@contextlib.contextmanager
def _default_dtype(dtype: torch.dtype):
    """torch's default dtype set to ``dtype`` inside the block (and back after it)."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


def _sum_over_samples(x: torch.Tensor) -> torch.Tensor:
    """``x [B, T, D]`` summed over ``T`` in sample order (a running sum), so that samples
    after a scenario's own (a batch's padding, zero) leave its sum's bits as they are:
    ``sum`` reduces in blocks that depend on ``T``, and a scenario alone and in a batch
    got normalizations ~1e-15 apart."""
    return x.cumsum(1)[:, -1]


@dataclass
class Normalization:
    """Per-scenario affine maps of the GP: ``z_n = (z - offset) / scale``, ``y_n = y / y_scale``.

    Attributes:
        offset, scale: ``[B, 5]`` input offset and scale (units of ``[V, beta, r, delta, F_xr]``).
        y_scale: ``[B, 3]`` target scale.
    """

    offset: torch.Tensor
    scale: torch.Tensor
    y_scale: torch.Tensor

    @classmethod
    def from_data(cls, z: torch.Tensor, y: torch.Tensor,
                  valid: torch.Tensor | None = None) -> Normalization:
        """Per scenario: mean/std of ``z [B, T, 5]`` and RMS of ``y [B, T, 3]`` over the
        ``valid [B, T]`` samples (floored; a scenario without samples gets offset 0 and the
        floors)."""
        valid = torch.ones(z.shape[:2], dtype=torch.bool, device=z.device) if valid is None \
            else valid
        w = valid.to(z.dtype).unsqueeze(-1)
        n = _sum_over_samples(w)                                      # [B, 1]
        mean = _sum_over_samples(w * z) / n.clamp(min=1)
        var = _sum_over_samples(w * (z - mean[:, None]) ** 2) / (n - 1).clamp(min=1)
        floor_z = z.new_tensor([0.1, 0.01, 0.01, 0.005, 50.0])
        rms = (_sum_over_samples(w * y**2) / n.clamp(min=1)).sqrt()
        return cls(offset=mean, scale=var.sqrt().clamp(min=floor_z),
                   y_scale=rms.clamp(min=1e-4))

    def where(self, mask: torch.Tensor, other: Normalization) -> Normalization:
        """This normalization where ``mask [B]``, ``other`` elsewhere."""
        m = mask[:, None]
        return Normalization(torch.where(m, self.offset, other.offset),
                             torch.where(m, self.scale, other.scale),
                             torch.where(m, self.y_scale, other.y_scale))

    def replicated(self, num_scenarios: int) -> Normalization:
        """One scenario's normalization (``[1, *]`` or, from format-1 files, ``[*]``) for
        ``num_scenarios``."""
        rep = lambda t: t.reshape(-1, t.shape[-1]).expand(num_scenarios, -1).clone()  # noqa: E731
        return Normalization(rep(self.offset), rep(self.scale), rep(self.y_scale))

    def inputs(self, z: torch.Tensor) -> torch.Tensor:
        """Normalized ``z [B, *T, 5]``."""
        shape = (z.shape[0],) + (1,) * (z.ndim - 2) + (z.shape[-1],)
        return (z - self.offset.reshape(shape)) / self.scale.reshape(shape)


class BatchResidualGP(gpytorch.models.ExactGP):
    """``B x 3`` exact GPs with SE-ARD kernels, one GPyTorch model.

    Args:
        train_z: ``[B, M, 5]`` normalized inputs (shared by the 3 outputs).
        train_y: ``[B, M, 3]`` normalized targets.
        min_lengthscale, max_lengthscale: Bounds of the lengthscales (normalized units);
            None: only positive (GPyTorch's default parameterization).
    """

    def __init__(self, train_z: torch.Tensor, train_y: torch.Tensor,
                 min_lengthscale: float | None = None,
                 max_lengthscale: float | None = None):
        if train_z.ndim != 3 or train_z.shape[-1] != INPUT_DIM:
            raise ShapeError(f"train_z must be [B, M, 5], got {list(train_z.shape)}")
        if train_y.shape != (*train_z.shape[:-1], OUTPUT_DIM):
            raise ShapeError(f"train_y must be [B, M, 3], got {list(train_y.shape)}")
        B = train_z.shape[0]
        batch = torch.Size([B, OUTPUT_DIM])
        # GPyTorch makes its parameters and constraint bounds in torch's default dtype: in
        # the data's from the start (a float32 default made the noise bound 1e-4 another
        # number in float64, and the fits with it)
        with _default_dtype(train_z.dtype):
            likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch)
            inputs = train_z.unsqueeze(1).expand(B, OUTPUT_DIM, *train_z.shape[1:])
            super().__init__(inputs, train_y.transpose(1, 2), likelihood)
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)
            lower = MIN_LENGTHSCALE if min_lengthscale is None else min_lengthscale
            if max_lengthscale is not None:
                bound = gpytorch.constraints.Interval(lower, max_lengthscale)
            else:
                bound = None if min_lengthscale is None else \
                    gpytorch.constraints.GreaterThan(min_lengthscale)
            self.covar_module = gpytorch.kernels.ScaleKernel(
                gpytorch.kernels.RBFKernel(ard_num_dims=INPUT_DIM, batch_shape=batch,
                                           lengthscale_constraint=bound),
                batch_shape=batch)
        self.to(train_z.dtype)

    def forward(self, z):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    def hyperparameters(self) -> dict[str, torch.Tensor]:
        """Constrained values: ``lengthscale [B,3,5]``, ``outputscale [B,3]``, ``noise [B,3]``."""
        return {"lengthscale": self.covar_module.base_kernel.lengthscale[..., 0, :].detach(),
                "outputscale": self.covar_module.outputscale.detach(),
                "noise": self.likelihood.noise[..., 0].detach()}

    def predict(self, z: torch.Tensor):
        """GPyTorch's latent posterior at normalized ``z [B, P, 5]``: mean, variance ``[B, P, 3]``.

        Large test sets are chunked (GPyTorch 1.15 builds the full P x P test covariance).
        """
        self.eval()
        means, variances = [], []
        with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
            for chunk in z.split(512, dim=1):
                f = self(chunk.unsqueeze(1).expand(z.shape[0], OUTPUT_DIM, *chunk.shape[1:]))
                means.append(f.mean.transpose(1, 2))
                variances.append(f.variance.transpose(1, 2))
        return torch.cat(means, 1), torch.cat(variances, 1)
