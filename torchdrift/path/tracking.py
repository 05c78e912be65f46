"""Look-ahead-error path tracking (paper Sec. IV-A).

The look-ahead error ``e_la = e + x_la sin(phi + beta - phi_p)`` (``x_la = 30 m``) feeds a
PID whose output is a curvature correction ``dk``; the reference curvature for the
drift equilibrium is ``k_eq = k_p + dk``. The sign convention (``e > 0``: left of the
path) makes a positive ``e_la`` call for a smaller curvature, so ``dk = -PID(e_la)``.
The integrator has conditional anti-windup: it is frozen while ``dk`` is saturated and
the error would drive it further into saturation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from torchdrift._checks import require_nonnegative, require_positive
from torchdrift.dynamics.path_errors import PathPreview
from torchdrift.errors import ParameterError
from torchdrift.path.frenet import FrenetState, wrap_angle
from torchdrift.path.track import Track


@dataclass(frozen=True)
class PathTrackingParams:
    """Look-ahead PID settings.

    Attributes:
        look_ahead: ``x_la`` in m.
        kp: Proportional gain in 1/m^2 (curvature per metre of look-ahead error).
        ki: Integral gain in 1/(m^2 s).
        kd: Derivative gain in s/m^2.
        dk_max: Saturation of ``|dk|`` in 1/m.
        k_eq_min, k_eq_max: Range of the reference curvature ``k_eq`` in 1/m: a too small
            curvature asks for a very fast drift (``V_eq`` grows like ``sqrt(R)``), which
            the MPC chases with full throttle into a spin. A track that goes beyond the
            range widens it (:func:`curvature_bounds`): a fixed range would make the car
            turn tighter than a wider arc (R = 60 m with 1/50: it left the track inside).
        curvature_preview: ``k_p`` is read this many seconds ahead of the foot point
            (at ``s + V * curvature_preview``; 0: at the foot point, the paper). On the
            default track 0.7 s compensates the lag of the drift state behind a new
            equilibrium (without it lap 1 leaves the track, see ``docs/results.md``).
        stage_references: Give the MPC one equilibrium per horizon stage ``i``, for the
            curvature at ``s + V (curvature_preview + i T_s)`` (True), or one equilibrium
            for the whole horizon (False, the paper; True lost the drift in lap 1 on the
            default track).
        yaw_rate_from_speed: The MPC's yaw-rate reference is ``V k_eq`` at the measured
            speed ``V`` (the yaw rate that follows the path at the speed the car has)
            instead of the equilibrium's ``V_eq k_eq`` (False, the paper).
        braking_deceleration: Speed feed-forward from the curvature ahead (not in the
            paper; 0: off): the reference curvature is at least the one whose drift speed
            lets the car brake, at this many m/s^2, to the drift speed of every tighter
            point ahead (:func:`braking_curvature`), so it slows down before a tight arc
            instead of arriving too fast for it.
        reference_acceleration: Keep the speed reference within ``a N T_s`` (m/s) of the
            measured speed (``a`` in m/s^2, not in the paper; 0: off): where the steering-
            fixed equilibrium runs faster or slower than that, the reference is the drift
            equilibrium of the same curvature at the nearest reachable speed with the
            steering free (:func:`~torchdrift.equilibrium.solve_drift_equilibrium_at_speed`),
            so the MPC is not asked for a speed change the horizon cannot make (it would
            trade body slip for it). Where that equilibrium is not a drift with its input in
            the OCP's box (below the family's lowest speed there is none), the steering-fixed
            one stays.
        correct_equilibrium: The PID correction ``dk`` enters the drift equilibrium
            (True, the paper); False: the equilibrium is taken at ``k_p`` and ``dk`` acts
            through the yaw-rate reference only (with ``yaw_rate_from_speed``), so a lateral
            correction does not also move the speed reference.
        curvature_learning_gain: Learn a gain ``theta`` of the reference curvature's
            deviation from the track's mean, ``k_eq = k_p + theta (k_p - k_mean) + dk``,
            from lap to lap (not in the paper; 0: off): the share of a secant step that
            makes the lap's lateral error uncorrelated with the curvature
            (:mod:`torchdrift.path.lap_learning`).
        curvature_learning_max_step: Bound of one lap's change of ``theta``.
        curvature_learning_max: Bound of ``|theta|``.
        recovery_slip: A car out of its drift (not in the paper; 0: off) is given a grip
            turn to recover instead of the drift references: from where its counter-
            steered body slip exceeds the reference's by more than this many degrees (it
            over-rotates) or it yaws against the path (``|r| > 0.3`` rad/s opposite to a
            curvature above ``1/100`` m), the references of the path's curvature are the
            kinematic grip turn at the speed the car has (at most the speed at 0.8 of the
            controller's friction), until its body slip is within 5 degrees and its yaw
            rate turns with the path; then the drift references again (the MPC re-enters
            the drift as it does after a lap's start).
        grip_curvature: Drift only where the path turns at least this tightly (1/m, not
            in the paper; 0: everywhere): where the path's curvature at the preview point
            is below it (a straight, a wide arc, a bend the other way), the references
            are the grip turn of the path's curvature (as in a recovery) until it rises
            above ``GRIP_HYSTERESIS`` times this, then the drift references (the MPC enters
            the drift). A drift runs at the friction limit, ``V^2 k`` nearly the same
            along the family of equilibria, so a wide arc's drift is fast (26 m/s at R =
            72 m, mu = 1) and, using all the grip sideways, cannot shed that speed before
            a tight corner; a straight has no drift equilibrium at all.
        grip_braking: A grip section's speed is the car's, at most the one from which it
            brakes at ``grip_braking * mu g`` (``mu`` the controller's friction) to the
            drift speed of every tighter point ahead (:func:`braking_curvature`), so it
            arrives at the next drift no faster than that drift runs, and no slower than
            the drift of the tightest curvature in range (the car's own speed, step by
            step, would ratchet down with the drag where no drift is ahead, e.g. a track
            too wide to drift anywhere).
        drift_both_ways: Drift right-hand corners too (not in the paper; off: the
            controller drifts left, ``delta_eq < 0``, a right-hand bend wider than
            ``1/k_eq_min`` is a grip section and a tighter one asks for a left drift): the
            reference curvature's magnitude is limited to ``[k_eq_min, k_eq_max]`` with the
            path's sign, the equilibria's steering takes the opposite sign
            (``-sign(k) |delta_eq|``), grip sections and braking read ``|k|``.
        drift_entry_braking: Out of a grip section, the drift's reference curvature is
            raised to the one the car can brake from at ``grip_braking`` for the corner
            ahead (the curvature just past a grip section is the corner's wide entry,
            whose drift asks for more speed than the corner's), until nothing ahead needs
            that (not in the paper; off: the preview curvature's drift at once).
        min_drift_fraction: A car that drifted less than this share of a lap's steps where
            the path asked for a drift corners in grip from the next step on, as in a grip
            section everywhere (not in the paper; 0: off; needs ``grip_curvature``): on
            roads grippier than the controller believes (mu 1.3-1.4) or for cars heavier
            than the model's at mu 1.2, the rear never broke loose under the drift
            references (5-40 % of a lap drifting), the car cornered 1-3 m off the path and
            left the track where the MPC counter-steered from grip; in grip it tracks
            0.1-0.6 m (docs/results.md, forty-second session). A lap that drifted more
            than this is left as it is.
        cold_start_at_switch: Where a row's references switch between a drift and a grip
            turn (a recovery or a grip section begun or ended), its MPC step is also
            solved from the cold start and keeps the cheaper solution (not in the paper;
            off: the warm start alone): the shifted plan of the drift held the solver at
            the counter-steer's bound through a recovery's grip turn (a converged local
            optimum, 0.6 s at the lock while the car yawed out of the corner;
            docs/results.md, forty-second session).
    """

    look_ahead: float = 30.0
    kp: float = 0.002
    ki: float = 0.0002
    kd: float = 0.0
    dk_max: float = 0.01
    k_eq_min: float = 1 / 50
    k_eq_max: float = 1 / 16
    curvature_preview: float = 0.7
    stage_references: bool = False
    yaw_rate_from_speed: bool = False
    correct_equilibrium: bool = True
    braking_deceleration: float = 0.0
    reference_acceleration: float = 0.0
    curvature_learning_gain: float = 0.0
    curvature_learning_max_step: float = 0.15
    curvature_learning_max: float = 0.3
    recovery_slip: float = 0.0
    grip_curvature: float = 0.0
    grip_braking: float = 0.3
    drift_both_ways: bool = False
    drift_entry_braking: bool = False
    min_drift_fraction: float = 0.0
    cold_start_at_switch: bool = False

    def __post_init__(self):
        for name in ("dk_max", "curvature_learning_max_step", "curvature_learning_max",
                     "grip_braking"):
            require_positive(f"PathTrackingParams.{name}", getattr(self, name))
        for name in ("look_ahead", "kp", "ki", "kd", "curvature_preview", "braking_deceleration",
                     "reference_acceleration", "curvature_learning_gain", "recovery_slip",
                     "grip_curvature", "min_drift_fraction"):
            require_nonnegative(f"PathTrackingParams.{name}", getattr(self, name))
        if self.min_drift_fraction > 1:
            raise ParameterError("PathTrackingParams.min_drift_fraction is a share of a "
                                 f"lap's steps (0-1), got {self.min_drift_fraction}")
        if self.min_drift_fraction > 0 and self.grip_curvature == 0:
            raise ParameterError("PathTrackingParams.min_drift_fraction needs grip_curvature "
                                 "> 0 (its grip turns are a grip section's)")
        if not 0 < self.k_eq_min < self.k_eq_max:
            raise ParameterError("PathTrackingParams needs 0 < k_eq_min < k_eq_max")
        if not (self.correct_equilibrium or self.yaw_rate_from_speed):
            raise ParameterError("PathTrackingParams.correct_equilibrium = False needs "
                                 "yaw_rate_from_speed = True (else dk acts nowhere)")


GRIP_HYSTERESIS = 1.15    # a grip section ends where the curvature ahead rises above this x


def grip_turn(curvature: torch.Tensor, speed: torch.Tensor, mu: torch.Tensor, a, b,
              g: float = 9.81) -> tuple[torch.Tensor, torch.Tensor]:
    """The kinematic grip turn of ``curvature [B, S]`` (1/m) for cars at ``speed [B]``
    (m/s) on a friction ``mu [B]`` with axle distances ``a``, ``b`` (m, floats or
    ``[B]``): ``x [B, S, 3] = (V, atan(b k), V k)``, ``u [B, S, 2] = (atan((a + b) k), 0)``,
    ``V`` the speed, at most ``sqrt(0.8 mu g / |k|)`` (a turn within the tires' grip)."""
    k = curvature
    a, b = (torch.as_tensor(v, dtype=k.dtype).reshape(-1, 1) for v in (a, b))
    V = torch.minimum(speed[:, None],
                      torch.sqrt(0.8 * mu[:, None] * g / k.abs().clamp(min=1e-6)))
    x = torch.stack((V, torch.atan(b * k), V * k), -1)
    u = torch.stack((torch.atan((a + b) * k), torch.zeros_like(k)), -1)
    return x, u


def course_error(frenet: FrenetState, psi: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """``chi = psi + beta - phi_p`` (rad, wrapped), ``[B]``: the velocity's direction
    against the path's tangent."""
    return wrap_angle(psi + beta - frenet.phi_p)


def look_ahead_error(frenet: FrenetState, psi: torch.Tensor, beta: torch.Tensor,
                     look_ahead: float) -> torch.Tensor:
    """``e_la = e + x_la sin(psi + beta - phi_p)`` in m, ``[B]``."""
    return frenet.e + look_ahead * torch.sin(course_error(frenet, psi, beta))


def curvature_ahead(track: Track, frenet: FrenetState, speed: torch.Tensor,
                    seconds: torch.Tensor) -> torch.Tensor:
    """Path curvature ``[B, S]`` (1/m) at ``s + V * seconds[j]`` (``seconds [S]``, in s).

    The drift state follows a new equilibrium with a lag (the speed most: ~7 m/s between
    R = 20 and 45 m at a few m/s^2), so references taken from the curvature ahead keep the
    car closer to a path whose curvature keeps changing. ``seconds = [0]`` gives the foot
    point's curvature (the paper's ``k_p``).
    """
    return track.at(frenet.s[:, None] + speed[:, None] * seconds.to(speed))[2]


def braking_curvature(track: Track, frenet: FrenetState, speed: torch.Tensor,
                      lateral_acceleration: torch.Tensor, deceleration: float | torch.Tensor,
                      points: int = 40, both_ways: bool = False) -> torch.Tensor:
    """The curvature ``[B]`` (1/m) whose drift speed lets the car brake in time for the
    path ahead.

    A drift at curvature ``k`` runs at about ``V^2 = a_y / k`` (``a_y``: the drift's
    lateral acceleration, nearly the same along the family of equilibria). To reach the
    drift speed of the point ``d`` ahead at the deceleration ``a`` the car must not be
    faster than ``V^2 = a_y / k(d) + 2 a d`` now, the drift speed of the curvature
    ``k(d) / (1 + 2 a d k(d) / a_y)``; the result is the largest of these over the
    ``points`` samples up to the braking distance ``V^2 / (2 a)``.

    Args:
        track: The path (or each row's).
        frenet: The projection of the cars now.
        speed: ``[B]`` speed now (m/s).
        lateral_acceleration: ``[B]`` ``a_y = V_eq r_eq`` of the drift reference (m/s^2).
        deceleration: ``a`` in m/s^2 (> 0), a float or ``[B]``.
        points: Samples ahead.
        both_ways: Brake for right-hand bends too (``|k|``; else only ``k > 0``).
    """
    a = torch.as_tensor(deceleration, dtype=speed.dtype).expand_as(speed)[:, None]
    reach = speed.clamp(min=1.0)[:, None] ** 2 / (2 * a)
    d = reach * torch.linspace(0.0, 1.0, points).to(speed)                 # [B, points]
    k = track.at(frenet.s[:, None] + d)[2].to(speed)
    k = k.abs() if both_ways else k.clamp(min=0.0)
    a_y = lateral_acceleration.abs().clamp(min=1e-3)[:, None]
    return (k / (1 + 2 * a * d * k / a_y)).amax(-1)


def path_preview(track: Track, frenet: FrenetState, distance: torch.Tensor,
                 psi: torch.Tensor, beta: torch.Tensor, speed: torch.Tensor,
                 horizon_time: float, points: int = 41) -> PathPreview:
    """The path ahead for an MPC with path-error states (``OCPSettings.path_states``).

    The curvature table reaches 1.5 times the distance the car covers over the horizon at
    its speed now (``points`` samples from the foot point on); the errors are the lateral
    error, the course-angle error ``psi + beta - phi_p`` and the cumulative ``distance``.

    Args:
        track: The path (or each row's, a ``TrackSet``).
        frenet: The projection of the cars now (``[B]`` fields).
        distance: ``[B]`` cumulative distance along the path (m), the table's origin.
        psi, beta, speed: ``[B]`` heading (rad), slip angle (rad) and speed (m/s).
        horizon_time: ``N T_s`` in s.
        points: Table length ``G >= 2``.
    """
    spacing = 1.5 * speed.clamp(min=1.0) * horizon_time / (points - 1)
    ahead = frenet.s[:, None] + spacing[:, None] * torch.arange(points).to(spacing)
    errors = torch.stack((frenet.e, course_error(frenet, psi, beta), distance.to(speed)), -1)
    return PathPreview(curvature=track.at(ahead)[2].to(speed), spacing=spacing,
                       origin=distance.to(speed), errors=errors)


def curvature_bounds(track_curvature: torch.Tensor,
                     params: PathTrackingParams) -> tuple[float, float]:
    """The range of ``k_eq`` (1/m) on a track with the curvatures ``track_curvature``: the
    configured one, widened to ``0.9 x`` the track's smallest curvature (at most to half of
    ``k_eq_min``, so a straight does not ask for an unbounded drift speed) and ``1.25 x`` its
    largest (on the default track, R = 20-45 m, exactly the configured 1/50 and 1/16); with
    ``params.drift_both_ways``, of the magnitude."""
    if params.drift_both_ways:
        track_curvature = track_curvature.abs()
    lowest, highest = float(track_curvature.min()), float(track_curvature.max())
    lower = min(params.k_eq_min, max(0.9 * lowest, 0.5 * params.k_eq_min))
    return lower, max(params.k_eq_max, 1.25 * highest)


def turn_side(k: torch.Tensor, both_ways: bool) -> torch.Tensor:
    """``+1`` where the curvature ``k`` turns left (or is 0), ``-1`` right; all ``+1``
    unless ``both_ways`` (``path.drift_both_ways``: the controller drifts left only)."""
    if not both_ways:
        return torch.ones_like(k)
    return torch.where(k < 0, -1.0, 1.0).to(k)


def reference_curvature(k_p: torch.Tensor, dk: torch.Tensor, lower: torch.Tensor,
                        upper: torch.Tensor, both_ways: bool = False) -> torch.Tensor:
    """``k_eq = k_p + dk`` limited to ``[lower, upper]`` (1/m; e.g. per row ``[B, 1]``
    from :func:`curvature_bounds`), ``[B, S]``; ``both_ways``: its magnitude limited,
    with the sign of ``k_p`` (a left turn where ``k_p = 0``)."""
    if not both_ways:
        return torch.minimum(torch.maximum(k_p + dk, lower), upper)
    side = turn_side(k_p, both_ways)
    return side * torch.minimum(torch.maximum(side * (k_p + dk), lower), upper)


class LookAheadPID:
    """Batched PID from the look-ahead error to a curvature correction ``dk``.

    Args:
        params: Gains and limits.
        batch_shape: Leading shape of the scenarios, e.g. ``(B,)``.
        dtype: Tensor dtype of the internal state.
    """

    def __init__(self, params: PathTrackingParams, batch_shape=(1,), dtype=torch.float64):
        self.params = params
        self.integral = torch.zeros(batch_shape, dtype=dtype)
        self.previous = None

    def __call__(self, e_la: torch.Tensor, dt: float) -> torch.Tensor:
        """Curvature correction ``dk [B]`` in 1/m for the look-ahead error ``e_la [B]`` (m)."""
        p = self.params
        if self.previous is None:
            derivative = torch.zeros_like(e_la)
        else:
            derivative = (e_la - self.previous) / dt
        self.previous = e_la
        trial = self.integral + e_la * dt
        raw = -(p.kp * e_la + p.ki * trial + p.kd * derivative)
        saturated = raw.abs() > p.dk_max
        winding = saturated & (torch.sign(raw) == torch.sign(-e_la))
        self.integral = torch.where(winding, self.integral, trial)
        dk = -(p.kp * e_la + p.ki * self.integral + p.kd * derivative)
        return dk.clamp(-p.dk_max, p.dk_max)

    def reset(self, mask: torch.Tensor | None = None):
        """Zero the integrator (for all scenarios, or where ``mask [B]`` is true)."""
        if mask is None:
            self.integral = torch.zeros_like(self.integral)
            self.previous = None
        else:
            self.integral = torch.where(mask, torch.zeros_like(self.integral), self.integral)
