"""A curvature gain learned from lap to lap (not in the paper).

On the default track a lap's lateral error follows the track's curvature: each lap's error
profile correlates with ``k(s)`` by 0.92-0.99, in phase (the car sits left, inside, on the
tight arcs, right on the wide ones), and repeats from lap to lap. The reference curvature
``k_eq`` gets a feed-forward that scales the preview curvature's deviation from the track's
mean curvature ``k_mean`` (its total turn over its length),

    k_eq = k_p + theta (k_p - k_mean) + dk,

and ``theta`` is learned after each lap ``j`` from the lap's regression slope of the lateral
error on the curvature deviation at the car, ``p_j = sum e d / sum d^2`` (m^2, ``d = k(s) -
k_mean``), which it drives to zero by a secant step on ``p(theta)``::

    S_j = (p_j - p_j-1) / (theta_j - theta_j-1)          (where they differ by >= PROBE / 2)
    theta_j+1 = theta_j - gain p_j / S_j                (|step| <= max_step, |theta| <= max)

Before a slope is measured the step is ``+-PROBE`` with the sign of ``p_j``. The sign of
``S`` is measured, not assumed: the static reading (less curvature where the car sits
inside) is the wrong way round on the default track, whose loop answers the track's
curvature pattern late, nearly in anti-phase (a lateral offset of the path at its 86 m
second harmonic: 120-160 degrees late); there a larger ``theta`` lowers ``p`` (``S`` about
-300 m^2 at mu 0.8-1.1) and the lateral error with it (``theta = 0.4`` fixed: laps 3-4 at
0.58-1.09 m against 1.15-1.65 m at mu 0.8-1.1; ``0.6`` spun mu 0.8 out in lap 1, hence
the bound). Each row (a scenario's arm) learns from its own laps; a lap not finished
teaches nothing.
"""

from __future__ import annotations

import torch

PROBE = 0.1
"""The first step of ``theta``, and twice the smallest change a slope is measured from."""


class CurvatureGainLearner:
    """Per-row ``theta`` learned from finished laps.

    Args:
        rows: Number of rows.
        gain: Share of the secant step taken (1: the root of the last two laps' line).
        max_step: Bound of one lap's change of ``theta``.
        max_gain: Bound of ``|theta|``.
    """

    def __init__(self, rows: int, gain: float, max_step: float, max_gain: float):
        self.gain, self.max_step, self.max_gain = gain, max_step, max_gain
        self.theta = torch.zeros(rows, dtype=torch.float64)
        self.slope = torch.full((rows,), torch.nan, dtype=torch.float64)       # S (m^2)
        self._last = torch.full((2, rows), torch.nan, dtype=torch.float64)     # theta, p
        self._moments = torch.zeros(2, rows, dtype=torch.float64)              # sum ed, dd

    def adapted(self, k_p: torch.Tensor, k_mean: torch.Tensor) -> torch.Tensor:
        """``k_p + theta (k_p - k_mean)`` ``[B, S]`` for the reference curvatures
        ``k_p [B, S]`` (1/m) about each row's mean ``k_mean [B]``."""
        return k_p + self.theta[:, None] * (k_p - k_mean[:, None])

    def record(self, deviation: torch.Tensor, e: torch.Tensor, rows: torch.Tensor) -> None:
        """Add one step of the ``rows [B]`` (bool): the curvature deviation ``d [B]`` (1/m)
        at the car and its lateral error ``e [B]`` (m)."""
        d = torch.where(rows, deviation, 0.0)
        self._moments += torch.stack((d * torch.where(rows, e, 0.0), d * d))

    @property
    def error_slope(self) -> torch.Tensor:
        """``p [B]`` (m^2) of the laps recorded so far (NaN where nothing was)."""
        ed, dd = self._moments
        return torch.where(dd > 0, ed / dd, torch.nan)

    def end_lap(self, finished: torch.Tensor, lap: torch.Tensor) -> None:
        """Learn from the lap ``lap [B]`` that the ``finished [B]`` (bool) rows just
        completed and start their next lap's record. The first lap teaches nothing: it
        starts from the initial state, not from a lap's end (on the default track its slope
        is half of the next laps'), and a GP arm's first GP lap is then run with the
        ``theta`` its twin has (measured: a probe in that lap spun a GP arm at mu 0.7)."""
        p, theta = self.error_slope, self.theta
        last_theta, last_p = self._last
        change = theta - last_theta
        learn = finished & torch.isfinite(p) & (lap > 1)
        measured = learn & (change.abs() >= 0.5 * PROBE) & (p != last_p)
        self.slope = torch.where(measured, (p - last_p) / change, self.slope)
        secant = -self.gain * p / self.slope
        step = torch.where(torch.isfinite(self.slope), secant, PROBE * torch.sign(p))
        self._last = torch.where(learn, torch.stack((theta, p)), self._last)
        self.theta = torch.where(
            learn, (theta + step.clamp(-self.max_step, self.max_step)).clamp(
                -self.max_gain, self.max_gain), theta)
        self._moments[:, finished] = 0.0
