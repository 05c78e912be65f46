"""Between-lap GP training: dictionary update and transactional hyperparameter refit.

:meth:`GPTrainer.update` takes one lap of logged transitions for all scenarios,

1. validates them: a scenario with non-finite valid samples is left out of the update
   (rolled back alone, ``TrainReport.rejected``); masked samples never enter the fit,
   whatever they hold,
2. forms the targets ``y = x_{i+1} - f_n(x_i, u_i)`` and offers the points to the
   distance dictionary (each scenario's normalization is fixed by its first lap),
3. refits the hyperparameters by Adam on the exact marginal likelihood in float64
   (compiled, :mod:`torchdrift.gp.compiled_fit`, the same loop as GPyTorch's),
   from the previous hyperparameters and from ``restarts`` random initializations,
   keeping per scenario the best; a scenario whose refit is non-finite or worse than
   its previous hyperparameters on the new dictionary keeps the previous ones,
4. rolls everything back (dictionary, normalization, model) if anything fails.

What it did is logged and returned as a :class:`TrainReport`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import gpytorch
import torch
from linear_operator.utils.errors import NotPSDError

from torchdrift._checks import require_positive
from torchdrift.dynamics.nominal import NominalModel
from torchdrift.errors import DataError, ParameterError, ShapeError
from torchdrift.gp.compiled_fit import compiled_fit, compiled_posterior
from torchdrift.gp.dictionary import DistanceDictionary
from torchdrift.gp.posterior import GPPosterior
from torchdrift.gp.residual import MIN_LENGTHSCALE, BatchResidualGP, Normalization

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainerSettings:
    """GP training settings.

    Attributes:
        capacity: Dictionary points per scenario (the paper's 50).
        iterations: Adam iterations per (re)start.
        learning_rate: Adam step size (on GPyTorch's raw parameters).
        restarts: Random restarts besides the warm start from the previous fit.
        seed: Seed of the random restarts.
        max_lengthscale: Upper bound of the kernel lengthscales in normalized input units
            (the inputs' standard deviations in the data); None: unbounded (the paper).
            A bound stops a fit on one closed-loop lap from reading a residual as
            nearly linear in an input and extrapolating it, so the mean returns to the
            nominal model, and the variance to its prior, within a few standard
            deviations of the data.
        min_lengthscale: Lower bound of the kernel lengthscales (same units); None: only
            positive (the paper). On noisy data a fit can explain the noise by
            lengthscales far below the dictionary's spacing (measured: 0.04 standard
            deviations of the yaw rate for the speed residual under 0.05 m/s sensor noise),
            a mean that swings between neighbouring points and a Jacobian the MPC cannot
            use; a bound of a fraction of the data's spread keeps the fit smooth.
    """

    capacity: int = 50
    iterations: int = 120
    learning_rate: float = 0.05
    restarts: int = 1
    seed: int = 0
    max_lengthscale: float | None = None
    min_lengthscale: float | None = None

    def __post_init__(self):
        if not (isinstance(self.capacity, int) and self.capacity >= 1):
            raise ParameterError(f"TrainerSettings.capacity must be an int >= 1, "
                                 f"got {self.capacity!r}")
        require_positive("TrainerSettings.learning_rate", self.learning_rate)
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ParameterError("TrainerSettings.iterations must be an int >= 1")
        if not (isinstance(self.restarts, int) and self.restarts >= 0):
            raise ParameterError("TrainerSettings.restarts must be an int >= 0")
        for name in ("min_lengthscale", "max_lengthscale"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float)
                                          and not isinstance(value, bool)
                                          and MIN_LENGTHSCALE < value < math.inf):
                raise ParameterError(f"TrainerSettings.{name} must be a finite number > "
                                     f"{MIN_LENGTHSCALE} (or None), got {value!r}")
        if None not in (self.min_lengthscale, self.max_lengthscale) and not (
                self.min_lengthscale < self.max_lengthscale):
            raise ParameterError("TrainerSettings needs min_lengthscale < max_lengthscale")


@dataclass
class TrainReport:
    """What one :meth:`GPTrainer.update` did.

    Attributes:
        accepted: The update was kept (False: rolled back, see ``reason``).
        reason: Why it was rolled back (empty when accepted).
        points: ``[B]`` dictionary sizes after the update.
        neg_mll: ``[B]`` final negative marginal log likelihood per scenario (sum of 3).
        kept_previous: ``[B]`` scenarios whose previous hyperparameters were kept.
        rejected: ``[B]`` scenarios whose lap was left out (non-finite valid samples);
            they are exactly as before the update.
    """

    accepted: bool
    reason: str = ""
    points: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    neg_mll: torch.Tensor = field(default_factory=lambda: torch.zeros(0))
    kept_previous: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    rejected: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))


class GPTrainer:
    """Owns the dictionary, the normalization and the fitted GPs of ``B`` scenarios.

    Args:
        num_scenarios: ``B``.
        settings: :class:`TrainerSettings`.
        nominal: The nominal model whose residual is learned.
    """

    def __init__(self, num_scenarios: int, settings: TrainerSettings | None = None,
                 nominal: NominalModel | None = None):
        self.settings = settings or TrainerSettings()
        self.nominal = nominal or NominalModel()
        self.dictionary = DistanceDictionary(num_scenarios, self.settings.capacity)
        self.normalization: Normalization | None = None
        self.model: BatchResidualGP | None = None
        self.updates = 0
        self.fits = torch.zeros(num_scenarios, dtype=torch.long)   # accepted refits per scenario

    @property
    def num_scenarios(self) -> int:
        return self.dictionary.num_scenarios

    def targets(self, x, u, x_next) -> torch.Tensor:
        """Residual targets ``x_{i+1} - f_n(x_i, u_i)`` of shape ``[B, T, 3]``."""
        return x_next - self.nominal.step(x, u)

    def _snapshot(self):
        model_state = None if self.model is None else {
            k: v.clone() for k, v in self.model.state_dict().items()}
        return self.dictionary.state(), self.normalization, model_state, self.model

    def _restore(self, snap):
        dict_state, self.normalization, model_state, self.model = snap
        self.dictionary.load_state(dict_state)
        if self.model is not None:
            self.model.load_state_dict(model_state)

    def update(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor,
               valid: torch.Tensor | None = None,
               scenarios: torch.Tensor | None = None) -> TrainReport:
        """Add one lap of transitions ``[B, T, *]`` and refit (transactionally).

        ``scenarios [B]`` (bool), if given, restricts the refit to those scenarios; the
        others keep their dictionary and hyperparameters exactly. A scenario whose valid
        samples hold NaN or infinities is left out the same way (``report.rejected``).

        Returns:
            :class:`TrainReport`; on failure the trainer is exactly as before the call.

        Raises:
            ShapeError: ``x, u, x_next, valid`` are not ``[B, T, 3], [B, T, 2], [B, T, 3],
                [B, T]`` with this trainer's ``B``.
        """
        self._check_shapes(x, u, x_next, valid, scenarios)
        x, u, x_next = (t.to(torch.float64) for t in (x, u, x_next))
        valid = torch.ones(x.shape[:2], dtype=torch.bool) if valid is None else valid.bool()
        selected = torch.ones(self.num_scenarios, dtype=torch.bool) if scenarios is None \
            else scenarios.bool()
        snap = self._snapshot()
        try:
            y = self.targets(x, u, x_next)
            z = torch.cat((x, u), -1)
            finite = torch.isfinite(z).all(-1) & torch.isfinite(y).all(-1)
            rejected = selected & (valid & ~finite).any(1)
            if rejected.any():
                log.warning("GP update: scenarios %s have non-finite valid samples; their "
                            "lap is left out", rejected.nonzero().flatten().tolist())
            selected = selected & ~rejected
            valid = valid & selected[:, None]
            if not valid.any():
                raise DataError("no finite valid samples to fit"
                                + (" (every selected scenario's lap has NaN or inf)"
                                   if rejected.any() else ""))
            # masked samples never enter the fit (0 * NaN is NaN)
            z = torch.where(valid[..., None], z, torch.zeros_like(z))
            y = torch.where(valid[..., None], y, torch.zeros_like(y))
            # Each scenario's normalization is fixed by its first lap of data (the lap that
            # gives its still empty dictionary its first points).
            first = valid.any(1) & (self.dictionary.count == 0)
            fresh = Normalization.from_data(z, y, valid)
            self.normalization = fresh if self.normalization is None else fresh.where(
                first, self.normalization)
            self.dictionary.offer(self.normalization.inputs(z), y, valid)
            report = self._refit(selected)
        except (DataError, RuntimeError, ValueError, NotPSDError) as exc:
            self._restore(snap)
            log.warning("GP update rolled back: %s", exc)
            return TrainReport(accepted=False, reason=str(exc))
        except BaseException:            # Ctrl-C mid-fit: leave the trainer as it was
            self._restore(snap)
            raise
        report.rejected = rejected
        if rejected.any():
            report.reason = (f"scenarios {rejected.nonzero().flatten().tolist()} left out: "
                             "non-finite valid samples")
        self.updates += 1
        self.fits += selected.long()
        log.info("GP update %d: %s points, -mll %s, kept previous for %d scenarios",
                 self.updates, self.dictionary.count.tolist(),
                 [round(v, 2) for v in report.neg_mll.tolist()], int(report.kept_previous.sum()))
        return report

    def observe(self, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor,
                valid: torch.Tensor | None = None,
                scenarios: torch.Tensor | None = None) -> bool:
        """Offer transitions ``[B, T, *]`` to the dictionary between refits (online).

        The hyperparameters and the normalization stay those of the last :meth:`update`;
        the GP conditions on the dictionary as the distance rule leaves it, so the
        posterior follows the data to where the car drives now (the MPC otherwise plans
        with a GP that has never seen the states it takes the car to). Only scenarios with
        a fit (and, if given, in ``scenarios [B]``) take points; non-finite ones are skipped.

        Returns:
            Whether the dictionary, and so the posterior, changed; ``False`` also where
            nothing was fitted yet or the new posterior is not positive definite (then the
            trainer is exactly as before the call).

        Raises:
            ShapeError: As :meth:`update`.
        """
        self._check_shapes(x, u, x_next, valid, scenarios)
        if self.model is None:
            return False
        x, u, x_next = (t.to(torch.float64) for t in (x, u, x_next))
        y = self.targets(x, u, x_next)
        z = torch.cat((x, u), -1)
        take = torch.isfinite(z).all(-1) & torch.isfinite(y).all(-1)
        take &= (self.dictionary.count > 0)[:, None]
        if valid is not None:
            take &= valid.bool()
        if scenarios is not None:
            take &= scenarios.bool()[:, None]
        if not take.any():
            return False
        snap = self._snapshot()
        self.dictionary.offer(self.normalization.inputs(torch.where(take[..., None], z, 0.0)),
                              torch.where(take[..., None], y, 0.0), take)
        if torch.equal(snap[0]["z"], self.dictionary.z):
            return False
        model = self._new_model()
        model.load_state_dict(self.model.state_dict(), strict=False)
        try:
            GPPosterior.from_model(model, self.normalization)
        except (RuntimeError, NotPSDError) as exc:
            self._restore(snap)
            log.warning("GP online update rolled back: %s", exc)
            return False
        self.model = model
        return True

    def _check_shapes(self, x, u, x_next, valid, scenarios) -> None:
        B = self.num_scenarios
        for name, t, d in (("x", x, 3), ("u", u, 2), ("x_next", x_next, 3)):
            if not isinstance(t, torch.Tensor) or t.ndim != 3 or t.shape[-1] != d:
                raise ShapeError(f"GPTrainer.update: {name} must be [B, T, {d}], got "
                                 f"{list(getattr(t, 'shape', []))}")
        lead = tuple(x.shape[:2])
        for name, t in (("u", u), ("x_next", x_next), ("valid", valid)):
            if t is not None and tuple(t.shape[:2]) != lead:
                raise ShapeError(f"GPTrainer.update: {name} has [B, T] = {list(t.shape[:2])}, "
                                 f"x has {list(lead)}")
        if lead[0] != B or (scenarios is not None and tuple(scenarios.shape) != (B,)):
            raise ShapeError(f"GPTrainer.update: this trainer holds {B} scenarios, the data "
                             f"has {lead[0]}" + ("" if scenarios is None else
                                                 f" and scenarios {list(scenarios.shape)}"))

    def _new_model(self, rows: torch.Tensor | None = None) -> BatchResidualGP:
        """The GP of the dictionary's scenarios ``rows`` (``None``: all), each padded to the
        whole batch's ``M`` (its data as in a model of all scenarios)."""
        z, y = self.dictionary.padded()
        y = y / self.normalization.y_scale[:, None, :]
        if rows is not None:
            z, y = z[rows], y[rows]
        return BatchResidualGP(z, y, min_lengthscale=self.settings.min_lengthscale,
                               max_lengthscale=self.settings.max_lengthscale)

    def _neg_mll(self, model: BatchResidualGP) -> torch.Tensor:
        """``[B]`` negative exact marginal log likelihood, summed over the 3 outputs (per GP
        in the fit's compiled arithmetic where it applies, so that which start or fit a
        scenario keeps does not depend on its batch)."""
        compiled = compiled_posterior(model)
        if compiled is not None:
            return compiled["neg_mll"].sum(-1)
        model.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
        with torch.no_grad():
            return -(mll(model(*model.train_inputs), model.train_targets)).sum(-1)

    def _fit(self, model: BatchResidualGP) -> torch.Tensor:
        """Adam on the exact marginal likelihood (compiled where it can be, GPyTorch's loop
        otherwise); returns :meth:`_neg_mll` of the fit."""
        st = self.settings
        if not compiled_fit(model, st.iterations, st.learning_rate):
            adam_fit(model, st.iterations, st.learning_rate)
        return self._neg_mll(model)

    def _refit(self, scenarios: torch.Tensor) -> TrainReport:
        """Fit the hyperparameters of the ``scenarios [B]`` (all of them on the first fit)
        and keep each one's previous ones where they explain its data better (a scenario's
        first fit on its own data is always taken); the other scenarios keep theirs. Only
        the refit scenarios are fitted, as a sub-batch (Adam and the likelihood act per
        scenario, GP by GP, so each one's fit is the one its run alone gives it, to the
        bit): a lap end of one scenario in a batch of 64 costs one scenario's fit, not 64
        (measured 13.8 s before)."""
        st = self.settings
        B = self.num_scenarios
        previous = self.model
        rows = torch.arange(B) if previous is None else scenarios.nonzero().flatten()
        # Restarts draw per scenario from (seed + its refit count): a batch refits each
        # scenario as a run of that scenario alone would.
        gens = [torch.Generator().manual_seed(st.seed + int(self.fits[b])) for b in rows]
        # every start's fit side by side in one batch (start r: block r of len(rows)
        # scenarios): the fits are independent per scenario, so this is each start's own
        # fit, at one batch's cost of GPyTorch's per-iteration overhead
        K, R = len(rows), st.restarts + 1
        starts = self._new_model(rows.repeat(R))
        # start 0: the current fit where it was one of the scenario's data; a scenario
        # whose first lap ends now (the batch's first fit gave it the placeholder point's)
        # starts where a run of it alone starts, from the initial parameters
        fitted_before = self.fits[rows] > 0
        if previous is not None:
            _place_rows(starts, _rows_of(previous.state_dict(), rows, B), torch.arange(K),
                        fitted_before)
        raw = starts.covar_module.base_kernel.raw_lengthscale
        for r in range(1, R):                                     # the others: random draws
            draws = [torch.randn(raw.shape[1:], generator=g, dtype=raw.dtype) for g in gens]
            with torch.no_grad():
                raw[r * K:(r + 1) * K] = torch.stack(draws)
        losses = self._fit(starts).reshape(R, K)
        losses = torch.where(torch.isfinite(losses), losses, torch.full_like(losses, torch.inf))
        fitted = self._new_model(rows)
        _best_start(fitted, starts, losses.argmin(0))
        neg_mll = self._neg_mll(fitted)
        model = self._new_model()
        kept = torch.zeros(B, dtype=torch.bool)
        if previous is None:
            model.load_state_dict(fitted.state_dict())
        else:
            model.load_state_dict(previous.state_dict(), strict=False)
            old_loss = self._neg_mll(model)                            # [B], the current data
            better = (neg_mll <= old_loss[rows]) | ~fitted_before
            _place_rows(model, fitted.state_dict(), rows, better)
            kept = torch.ones(B, dtype=torch.bool)
            kept[rows] = ~better
            neg_mll = old_loss.index_put((rows,), torch.where(better, neg_mll, old_loss[rows]))
        if not torch.isfinite(neg_mll).all():
            raise DataError("the refit produced a non-finite marginal likelihood")
        self.model = model
        return TrainReport(accepted=True, points=self.dictionary.count.clone(),
                           neg_mll=neg_mll, kept_previous=kept)

    def posterior(self) -> GPPosterior:
        """The fast closed-form posterior of the current fit (the MPC's residual).

        Raises:
            DataError: Nothing has been fitted yet.
        """
        if self.model is None:
            raise DataError("no GP fitted yet: call update() with a lap of data first")
        return GPPosterior.from_model(self.model, self.normalization, step_dt=self.nominal.dt)


def adam_fit(model: BatchResidualGP, iterations: int, learning_rate: float) -> None:
    """``iterations`` steps of ``torch.optim.Adam`` on GPyTorch's exact marginal likelihood
    of ``model``'s training data (summed over its GPs), in place."""
    model.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    opt = torch.optim.Adam(model.parameters(), lr=learning_rate)
    for _ in range(iterations):
        opt.zero_grad()
        loss = -mll(model(*model.train_inputs), model.train_targets).sum()
        loss.backward()
        opt.step()


def _per_scenario(value: torch.Tensor, B: int) -> bool:
    """Whether a state-dict entry of a ``B``-scenario model holds one slice per scenario
    (its first dimension is the batch: GPyTorch's batched parameters and buffers; others,
    e.g. scalars, are shared)."""
    return value.ndim > 0 and value.shape[0] == B


def _rows_of(state: dict, rows: torch.Tensor, B: int) -> dict:
    """The state dict of a ``B``-scenario model restricted to the scenarios ``rows``."""
    return {k: v[rows] if _per_scenario(v, B) else v for k, v in state.items()}


def _place_rows(target: BatchResidualGP, part: dict, rows: torch.Tensor,
                take: torch.Tensor) -> None:
    """Set the parameters of ``target``'s scenarios ``rows[take]`` to those in ``part``, the
    state dict of a model of the scenarios ``rows`` (``take [len(rows)]`` bool)."""
    B = target.train_targets.shape[0]
    merged = target.state_dict()
    for key, value in part.items():
        if _per_scenario(value, len(rows)) and _per_scenario(merged[key], B):
            merged[key] = merged[key].clone()
            merged[key][rows[take]] = value[take]
    target.load_state_dict(merged)


def _best_start(target: BatchResidualGP, starts: BatchResidualGP, choice: torch.Tensor) -> None:
    """Set each scenario ``k``'s parameters of ``target`` (``K`` scenarios) to those of
    start ``choice[k]`` in ``starts`` (``R`` starts of the ``K`` scenarios, start ``r`` in
    rows ``r K .. (r + 1) K - 1``)."""
    K, RK = choice.shape[0], starts.train_targets.shape[0]
    merged = target.state_dict()
    for key, value in starts.state_dict().items():
        if key in merged and _per_scenario(merged[key], K) and _per_scenario(value, RK):
            blocks = value.reshape(-1, *merged[key].shape)                # [R, K, ...]
            merged[key] = blocks[choice, torch.arange(K)]
    target.load_state_dict(merged)
