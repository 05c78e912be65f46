"""Online estimate of the controller's tire friction (not in the paper).

The paper's controller assumes the road's friction ``mu`` (its nominal model, the drift
equilibria, the first lap's plan); the GP corrects the model only between laps, from lap
2 on. Where the road is slipperier than assumed (mu 0.8 against a model's 1.0) the first,
nominal lap spins out before the GP has any data; with the true friction in the model the
same lap drifts (docs/results.md, seventeenth session). :class:`FrictionEstimator` reads
each scenario's ``mu`` from the measured transitions: a scalar extended Kalman filter per
scenario, the friction a random walk, the measurement the next state
``x_{k+1} = f_n(x_k, u_k; mu) + v`` of the nominal model (:class:`NominalModel`; with
``rear_ellipse_ratio``, its rear tire losing lateral grip to the drive force), its
Jacobian ``df_n/dmu`` by a central difference. The estimate is held in one ``[B]``
float64 tensor that a nominal model may share (:meth:`FrictionEstimator.share_with`), so
the MPC, the equilibria and the GP's targets see every update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchdrift.dynamics.nominal import NominalModel
from torchdrift.errors import ConfigError, ShapeError
from torchdrift.params import batch_size, replace_fields, replace_tensor_fields, select_params


@dataclass(frozen=True)
class FrictionEstimatorSettings:
    """Settings of :class:`FrictionEstimator` (off by default: the paper's fixed friction).

    Attributes:
        enabled: Estimate the controller's friction online (in the closed loop: while a
            row drives without its GP; a GP arm's estimate is frozen when its GP switches
            on, so the GP learns the residual of the model it then corrects).
        adapt_with_gp: Keep estimating a GP arm's friction once its GP drives, from the
            error of the nominal model plus the GP mean (the GP's next refit learns the
            residual of the model with the newer estimate).
        follow_drop_with_gp: With ``adapt_with_gp``: a GP arm's controller friction is
            held at its value when the GP switches on and follows the estimate only down,
            by as much as the estimate fell below its highest value since (a road
            slipperier than the one the GP learned on, e.g. a friction step; a frozen
            estimate believing 11 % more grip than the road lost the GP arm,
            docs/results.md, thirty-fourth session); its mass estimate stays frozen. The
            estimate with the GP mean reads a drift's friction near the road's (0.99 on a
            road of 1.0, the nominal model's 0.86-0.93), so its falls are the road's, not
            the drift's.
        absorb_rises_at_refit: With ``follow_drop_with_gp``: each accepted refit of a held
            row's GP (and each change of its posterior by online observations,
            ``protocol.gp_online_every``) lowers its estimate and the estimate's highest
            value to the held friction where above it
            (:meth:`FrictionEstimator.absorb_rises`): the GP has learned the grip the road
            had above it, so the estimate with the new GP mean would fall back, and that is
            not a fall of the road (without it, a road grippier by 15 % from lap 3 on put a
            GP arm's controller at 0.63 on a road of 0.805; resetting the hold to the
            controller's friction at every refit instead let the estimate's noise lower it
            lap after lap; docs/results.md, thirty-fourth and thirty-fifth sessions).
        gp_replaces_band: With ``follow_drop_with_gp``: the ``dead_band`` stands in for the
            nominal model's error in a drift until a GP learns that error: a learning arm's
            GP learns the residual of the model at the estimate itself
            (:attr:`FrictionEstimator.learned`), and when it switches on, its arm holds the
            estimate, not the estimate plus the band; its nominal twin keeps the band.
            Off by default: on the default car its GP arms track 0.39-0.88 m at every
            friction of 0.55-1.10 (the default 0.39-1.21), but on cars heavier than the
            model (1450-1500 kg) 1.4-2.6 m where the default's do 1.0-2.0 (docs/results.md,
            thirty-seventh session).
        initial_std: Prior standard deviation of ``mu`` about the nominal model's value.
        process_std: Random-walk standard deviation of ``mu`` per control step (how fast
            a change of the road, e.g. a friction step, is followed).
        measurement_std: Standard deviations ``[V (m/s), beta (rad), r (rad/s)]`` of the
            one-step model error other than the friction's (unmodelled dynamics, noise).
            Both are per control step (the defaults for T_s = 0.1 s; at 0.05 s about
            ``process_std / sqrt(2)`` and half the ``measurement_std``).
        bounds: Lowest and highest friction the estimate may take, as multiples of the
            nominal model's (default: never more grip than the model assumes; on a
            grippier road the estimate cost tracking, docs/results.md, seventeenth
            session; torchdrift's design lets it fall to 0.1: a floor of 0.3 held the
            controller at 0.4 on roads of 0.3 and below, forty-second session).
        rear_ellipse_ratio: The estimator's own model couples the rear tire's lateral force
            to the drive force by a friction ellipse of this longitudinal/lateral semi-axis
            ratio (:attr:`NominalParams.friction_ellipse_ratio`; the controller's model
            keeps its own). ``None``: the controller's model as it is (the paper's has no
            coupling, and its estimate then reads a drift's lost rear grip as a lower
            friction: 0.78 on a road of 1.0, docs/results.md, eighteenth session).
        dead_band: The controller's friction is ``max(min(estimate + dead_band mu0, mu0),
            estimate)`` (``mu0``: the nominal model's): it keeps ``mu0`` until the estimate
            is more than this fraction below it, and then runs this much above the estimate
            (0: the estimate itself); above ``mu0`` (``bounds[1] > 1``) it is the
            estimate. An estimator whose model is not the car's reads the nominal road
            slipperier in a drift (0.9 on a road of 1.0 in the first seconds of a drift,
            docs/results.md, twenty-third session), and a controller believing that loses
            the drift.
        band_above_nominal: The band also where the estimate is near or above ``mu0``:
            the believed friction is ``min(estimate + dead_band mu0, bounds[1] mu0)``, the
            estimator's low reading of a drift corrected on a grippier road too (without
            it a road of 1.15 was believed 1.07-1.09; with a ``reserve`` the controller
            then planned too far below the road; forty-seventh session). The prior too:
            before any data the believed friction is ``mu0`` plus the band.
        reserve: The controller plans and predicts with ``(1 - reserve)`` times the
            friction it believes (the estimate with its ``dead_band``, or a GP arm's held
            friction), a share of the road's grip kept in reserve (for the default car on
            the default track at mu 1.0 the lateral error's part that follows the
            curvature was 0.8-1.2 m, with the controller at 0.9 of the road's friction
            0.2-0.5 m; on a 35-45 m track and for a 1450 kg car the road's own friction
            tracked best). A learning arm's GP learns the residual against
            the believed friction (:attr:`FrictionEstimator.learned`), so its correction
            of the references does not learn the reserve away. 0 by default: 0.12 helps
            on the clothoid tracks of 20-45 m and cars near the model, but not on wider
            tracks, heavier cars or general paths (``configs/grip_reserve.toml``;
            docs/results.md, forty-seventh session).
        relative_band: The band is ``dead_band`` times the estimate instead of ``mu0``
            (``max(min(estimate (1 + dead_band), mu0), estimate)``): the same near ``mu0``,
            less above a slippery road's estimate (an estimator's relative error; 0.64
            instead of 0.7 for an estimate of 0.58).
        estimate_mass: Also estimate the car's mass, a second state of the filter (its
            prior the nominal model's ``m``), shared with the controller's model like the
            friction: a model whose rear tire is coupled to the drive force
            (:attr:`NominalParams.friction_ellipse_ratio`) is only as good as its axle
            loads, and a heavier car than the model's spun out (docs/results.md,
            thirty-third session). The drive force's share of the dynamics
            (``F_xr / m``) makes the mass observable apart from the friction.
        mass_initial_std, mass_process_std: Prior standard deviation and random walk per
            control step of the mass, as fractions of the nominal mass.
        mass_bounds: Lowest and highest mass, as multiples of the nominal mass.
        mass_band: The models read the mass estimate less this fraction of the nominal
            mass towards it (:attr:`FrictionEstimator.model_mass`: the nominal mass
            while the estimate is within the band): the estimate reads the nominal
            model's missing drag and rolling resistance as mass (1166-1181 kg for the
            model's own 1140 kg car), and a model that believed it tracked worse; a car
            much heavier than the model still gets most of its mass (forty-seventh
            session).
    """

    enabled: bool = False
    adapt_with_gp: bool = False
    follow_drop_with_gp: bool = False
    absorb_rises_at_refit: bool = True
    gp_replaces_band: bool = False
    initial_std: float = 0.5
    process_std: float = 0.003
    measurement_std: tuple[float, float, float] = (0.05, 0.01, 0.1)
    bounds: tuple[float, float] = (0.3, 1.0)
    rear_ellipse_ratio: float | None = None
    dead_band: float = 0.0
    relative_band: bool = False
    band_above_nominal: bool = False
    reserve: float = 0.0
    estimate_mass: bool = False
    mass_initial_std: float = 0.2
    mass_process_std: float = 1e-4
    mass_bounds: tuple[float, float] = (0.5, 2.0)
    mass_band: float = 0.0

    def __post_init__(self):
        for name in ("initial_std", "process_std", "dead_band", "reserve",
                     "mass_initial_std", "mass_process_std", "mass_band"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"friction.{name} must be a finite number >= 0, got {value!r}")
        if not self.reserve < 1:
            raise ConfigError(f"friction.reserve is a share of the believed friction, "
                              f"0 <= reserve < 1, got {self.reserve!r}")
        if len(self.measurement_std) != 3 or not all(
                math.isfinite(s) and s > 0 for s in self.measurement_std):
            raise ConfigError("friction.measurement_std needs 3 finite entries > 0 "
                              f"[V, beta, r], got {self.measurement_std!r}")
        for name in ("bounds", "mass_bounds"):
            bounds = getattr(self, name)
            lo, hi = bounds if len(bounds) == 2 else (math.nan, math.nan)
            if not (0 < lo < hi and math.isfinite(hi)):
                raise ConfigError(f"friction.{name} must be [lo, hi] with 0 < lo < hi, "
                                  f"got {bounds!r}")
        ratio = self.rear_ellipse_ratio
        if ratio is not None and not (isinstance(ratio, int | float) and math.isfinite(ratio)
                                      and ratio > 0):
            raise ConfigError(f"friction.rear_ellipse_ratio must be a finite number > 0 or "
                              f"absent, got {ratio!r}")
        if self.follow_drop_with_gp and not self.adapt_with_gp:
            raise ConfigError("friction.follow_drop_with_gp follows the estimate of "
                              "friction.adapt_with_gp: set both")
        if self.gp_replaces_band and not self.follow_drop_with_gp:
            raise ConfigError("friction.gp_replaces_band is what a GP arm holds under "
                              "friction.follow_drop_with_gp: set both")


class FrictionEstimator:
    """Per-scenario friction estimates ``mu [B]`` from measured transitions.

    Args:
        settings: :class:`FrictionEstimatorSettings`.
        mu0: ``[B]`` prior means (the nominal model's friction per scenario).
        m0: ``[B]`` the nominal model's mass per scenario (kg), the prior of the mass
            estimate (needed with ``settings.estimate_mass``).

    Attributes:
        mu, variance: ``[B]`` friction estimate and its variance.
        applied: ``[B]`` the controller's friction: ``(1 - reserve)`` times the believed
            one (see ``dead_band`` and ``reserve``).
        learned: ``[B]`` the friction of the model whose residual a learning arm's GP
            learns: the believed friction, or with ``gp_replaces_band`` the estimate until
            the row is held, then the believed friction.
        held, peak: ``[B]`` the believed friction at :meth:`hold` and the highest
            estimate since (``nan`` where not held; :meth:`absorb_rises` lowers the
            estimate and its highest value to the held friction).
        mass: ``[B]`` mass estimate in kg (``None`` without ``estimate_mass``).
        model_mass: ``[B]`` the mass the shared models read (kg): :attr:`mass` less
            ``mass_band`` towards the nominal mass (:attr:`mass` itself without a band;
            ``None`` without ``estimate_mass``).
    """

    _STEP = 1e-3          # central-difference step of df_n/dmu (and, relative, of df_n/dm)

    def __init__(self, settings: FrictionEstimatorSettings, mu0: torch.Tensor,
                 m0: torch.Tensor | None = None):
        self.settings = settings
        mu0 = mu0.to(torch.float64)
        self._bounds = mu0 * settings.bounds[0], mu0 * settings.bounds[1]     # [B] each
        self.mu = mu0.clamp(*self._bounds).clone()
        self._mu0 = mu0.clone()
        self.peak = torch.full_like(self.mu, math.nan)
        self.held = torch.full_like(self.mu, math.nan)
        self.applied, self.learned = torch.empty_like(self.mu), torch.empty_like(self.mu)
        self._set_controller_friction()
        self.variance = torch.full_like(self.mu, settings.initial_std ** 2)
        self._noise_precision = torch.tensor(settings.measurement_std,
                                             dtype=torch.float64) ** -2
        self.mass = self.model_mass = None
        if settings.estimate_mass:
            if m0 is None or m0.shape != mu0.shape:
                raise ShapeError(f"friction.estimate_mass needs the nominal masses m0 [B = "
                                 f"{mu0.shape[0]}], got {None if m0 is None else list(m0.shape)}")
            self._m0 = m0.to(torch.float64).clone()
            self.mass = self._m0.clone()
            self.model_mass = self.mass if settings.mass_band == 0 else self._m0.clone()
            self._mass_bounds = tuple(self._m0 * b for b in settings.mass_bounds)
            self._cov = torch.diag_embed(torch.stack(
                (self.variance, (settings.mass_initial_std * self._m0) ** 2), -1))

    def _believed_friction(self, mu: torch.Tensor) -> torch.Tensor:
        """The friction ``[B]`` the controller believes for the estimate ``mu [B]``
        (``dead_band`` below the nominal friction, the estimate itself above it, or the
        band everywhere with ``band_above_nominal``; a held row's :meth:`hold`), before
        its ``reserve``."""
        band = self.settings.dead_band * (mu if self.settings.relative_band else self._mu0)
        if self.settings.band_above_nominal:
            banded = torch.minimum(mu + band, self._bounds[1])
        else:
            banded = torch.maximum(torch.minimum(mu + band, self._mu0), mu)
        held = (self.held - (self.peak - mu)).clamp(min=self._bounds[0])
        return torch.where(torch.isnan(self.held), banded, held)

    def hold(self, rows: torch.Tensor) -> None:
        """From now on the believed friction of the ``rows [B]`` (bool) is its present
        value (``gp_replaces_band``: the estimate) less the estimate's fall below its
        highest value since (``follow_drop_with_gp``; rows already held keep their hold)."""
        new = rows & torch.isnan(self.held)
        self.held.copy_(torch.where(new, self.learned, self.held))
        self.peak.copy_(torch.where(new, self.mu, self.peak))
        if self.settings.gp_replaces_band:
            self._follow()

    def absorb_rises(self, rows: torch.Tensor) -> None:
        """The estimate and its highest value of the held ``rows [B]`` (bool) lowered to
        their held friction where above it, the controller's recomputed
        (``absorb_rises_at_refit``: their GP has just learned the grip above it, so the
        estimate with its mean starts from there); other rows are untouched."""
        held = rows & ~torch.isnan(self.held)
        for t in (self.mu, self.peak):
            t.copy_(torch.where(held, torch.minimum(t, self.held), t))
        self._set_controller_friction()

    def _follow(self) -> None:
        """The controller's friction after an update of :attr:`mu` (the peaks first)."""
        self.peak.copy_(torch.maximum(self.peak, self.mu))        # nan stays nan
        self._set_controller_friction()

    def _set_controller_friction(self) -> None:
        """:attr:`applied` and :attr:`learned` from the estimate and the holds."""
        believed = self._believed_friction(self.mu)
        self.applied.copy_((1.0 - self.settings.reserve) * believed)
        if self.settings.gp_replaces_band:
            believed = torch.where(torch.isnan(self.held), self.mu, believed)
        self.learned.copy_(believed)

    def share_with(self, model: NominalModel) -> NominalModel:
        """``model`` (``B`` rows, or one car for all) whose friction is the controller's,
        :attr:`applied` (the believed friction less its ``reserve``): the returned
        model reads it at every call, updates included."""
        return NominalModel(self.shared_params(model.params))

    def shared_params(self, params, rows: slice = slice(None), learned: bool = False):
        """``params`` (of the scenarios ``rows`` of this estimator) with their friction the
        controller's (``learned``: :attr:`learned`, for a GP's targets) and, with
        ``estimate_mass``, their mass :attr:`model_mass`: views of the estimator's tensors, so
        every update is seen."""
        params = replace_tensor_fields(params, mu=(self.learned if learned else
                                                   self.applied)[rows])
        if self.mass is not None:
            params = replace_fields(params, {"vehicle": replace_tensor_fields(
                params.vehicle, m=self.model_mass[rows])})
        return params

    def update(self, model: NominalModel, x: torch.Tensor, u: torch.Tensor,
               x_next: torch.Tensor, active: torch.Tensor | None = None,
               coupled: bool = True, mass_active: torch.Tensor | None = None) -> None:
        """One filter step for the transitions ``x [B, 3]`` -> ``x_next [B, 3]`` under
        ``u [B, 2]`` of ``model`` (the parameters of its rows; its friction is replaced by
        the estimate, and where ``coupled``, its rear tire by the settings'
        ``rear_ellipse_ratio``; ``coupled=False`` where a learned residual in ``x_next``
        already carries the coupling). Rows not ``active [B]`` (bool) keep their estimate
        and variance; rows not ``mass_active [B]`` (default: ``active``) keep their mass.

        Raises:
            ShapeError: Shapes other than ``[B, 3], [B, 2], [B, 3]`` with this ``B``.
        """
        B = self.mu.shape[0]
        if x.shape != (B, 3) or u.shape != (B, 2) or x_next.shape != (B, 3):
            raise ShapeError(f"FrictionEstimator.update takes x, u, x_next of [{B}, 3], "
                             f"[{B}, 2], [{B}, 3], got {list(x.shape)}, {list(u.shape)}, "
                             f"{list(x_next.shape)}")
        h, params = self._STEP, model.params
        if coupled and self.settings.rear_ellipse_ratio is not None:
            params = replace_fields(params, {"friction_ellipse_ratio":
                                             float(self.settings.rear_ellipse_ratio)})

        if self.mass is not None:
            self._update_with_mass(params, x, u, x_next, active,
                                   active if mass_active is None else mass_active)
            return

        now, up, down = _predictions(params, x, u, (self.mu, self.mu + h, self.mu - h))
        innovation = x_next - now
        jacobian = (up - down) / (2 * h)                                          # [B, 3]
        prior = self.variance + self.settings.process_std ** 2
        information = (jacobian ** 2 * self._noise_precision).sum(-1)             # J^T R^-1 J
        variance = 1.0 / (1.0 / prior + information)
        mu = self.mu + variance * (jacobian * self._noise_precision * innovation).sum(-1)
        ok = torch.isfinite(mu) & torch.isfinite(variance)
        if active is not None:
            ok &= active
        self.mu.copy_(torch.where(ok, mu.clamp(*self._bounds), self.mu))
        self._follow()
        self.variance.copy_(torch.where(ok, variance, self.variance))

    def _update_with_mass(self, params, x, u, x_next, active, mass_active) -> None:
        """:meth:`update` of the two-state filter ``[mu, m]`` (``settings.estimate_mass``):
        the information form with a ``[B, 2, 2]`` covariance, the Jacobian by central
        differences."""
        h, hm, st = self._STEP, self._STEP * self._m0, self.settings

        mu, m = self.mu, self.mass
        now, mu_up, mu_down, m_up, m_down = _predictions(
            params, x, u, (mu, mu + h, mu - h, mu, mu), (m, m, m, m + hm, m - hm))
        innovation = x_next - now                                                # [B, 3]
        jacobian = torch.stack(((mu_up - mu_down) / (2 * h),
                                (m_up - m_down) / (2 * hm)[:, None]), -1)        # [B, 3, 2]
        walk = torch.stack((torch.full_like(mu, st.process_std ** 2),
                            (st.mass_process_std * self._m0) ** 2), -1)
        prior = self._cov + torch.diag_embed(walk)
        information = torch.einsum("bki,k,bkj->bij", jacobian, self._noise_precision, jacobian)
        cov = torch.linalg.inv(torch.linalg.inv(prior) + information)
        step = torch.einsum("bij,bkj,k,bk->bi", cov, jacobian, self._noise_precision,
                            innovation)
        new_mu, new_m = mu + step[:, 0], m + step[:, 1]
        ok = torch.isfinite(new_mu) & torch.isfinite(new_m) & torch.isfinite(cov).all(-1).all(-1)
        if active is not None:
            ok &= active
        self.mu.copy_(torch.where(ok, new_mu.clamp(*self._bounds), mu))
        mass_ok = ok if mass_active is None else ok & mass_active
        self.mass.copy_(torch.where(mass_ok, new_m.clamp(*self._mass_bounds), m))
        if self.model_mass is not self.mass:
            excess = self.mass - self._m0
            self.model_mass.copy_(self._m0 + torch.sign(excess) * (
                excess.abs() - self.settings.mass_band * self._m0).clamp(min=0.0))
        self._follow()
        self._cov.copy_(torch.where(ok[:, None, None], cov, self._cov))
        self.variance.copy_(self._cov[:, 0, 0])


def _predictions(params, x: torch.Tensor, u: torch.Tensor, frictions, masses=None):
    """The nominal model's next states ``[B, 3]`` from ``x [B, 3]``, ``u [B, 2]`` under
    ``params`` for each friction ``[B]`` of ``frictions`` (and, with ``masses``, each mass
    ``[B]`` beside it): one model on the variants stacked ``[V B]`` (one call instead of
    ``V``: the filter's central differences are glue-bound on small batches)."""
    B, V = x.shape[0], len(frictions)
    if batch_size(params) is not None:
        params = select_params(params, torch.arange(B, device=x.device).repeat(V))
    if masses is not None:
        params = replace_fields(params, {"vehicle": replace_fields(
            params.vehicle, {"m": torch.cat(masses)})})
    step = NominalModel(params, mu=torch.cat(frictions)).step(x.repeat(V, 1), u.repeat(V, 1))
    return step.reshape(V, B, 3).unbind(0)
