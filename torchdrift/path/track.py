"""Closed tracks from a curvature profile ``k(s)`` or from waypoints; batches of tracks.

A track is stored as a dense table over arclength ``s in [0, L)``: position ``(X, Y)``,
path angle ``phi_p`` and curvature ``k``. From a curvature profile the table is the
integral ``phi_p(s) = phi_0 + int k``, ``X' = cos(phi_p)``, ``Y' = sin(phi_p)``: the
angle is integrated exactly (``k`` piecewise linear: clothoid segments), the position
by composite Simpson on sub-intervals of ``ds / 8``.

The default :func:`clothoid_track` is point-symmetric (its second half is its first
half turned by pi), so it closes exactly once its half turns by pi: radius between
45 m and 20 m, joined by clothoids, always turning left (the drift direction of
``delta_eq = -20 deg``).

A :class:`TrackSet` holds the tracks of a batch of scenarios (each its own track, of any
length) for the batched Frenet projection and curvature look-ups.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial

import numpy as np
import torch

from torchdrift.errors import ParameterError


class Track:
    """A closed reference path as a dense table (all tensors ``[M]``, float64).

    Attributes:
        s: Arclength of the table points in m, ``s[0] = 0``, spacing ``ds``.
        xy: ``[M, 2]`` positions in m.
        phi: Path angle in rad (unwrapped, so it grows by ``2 pi`` per lap on a loop).
        k: Curvature in 1/m.
        length: Total length ``L`` in m (the point ``s = L`` is the start again).
        mirrored: The track is the mirror image (``Y -> -Y``) of the one it was built from
            (:meth:`mirror`).
    """

    def __init__(self, s, xy, phi, k, length: float, mirrored: bool = False):
        self.s, self.xy, self.phi, self.k = s, xy, phi, k
        self.length = float(length)
        self.mirrored = mirrored
        self._as_set: TrackSet | None = None

    @property
    def ds(self) -> float:
        return float(self.s[1] - self.s[0])

    @classmethod
    def from_curvature(cls, knots_s: Sequence[float], knots_k: Sequence[float],
                       ds: float = 0.1, start=(0.0, 0.0), heading: float = 0.0) -> Track:
        """Track whose curvature is linear between knots ``(s_i, k_i)`` (clothoid segments).

        Args:
            knots_s: Increasing arclengths in m; ``knots_s[0] = 0``, the last is the length.
            knots_k: Curvatures in 1/m at the knots (``k[-1]`` should equal ``k[0]`` on a loop).
            ds: Table spacing in m.
            start: Start position in m.
            heading: Start path angle in rad.

        Raises:
            ParameterError: Knots not increasing, lengths differ, or ``ds`` not positive.
        """
        s_k = torch.as_tensor(knots_s, dtype=torch.float64)
        k_k = torch.as_tensor(knots_k, dtype=torch.float64)
        if s_k.ndim != 1 or s_k.shape != k_k.shape or len(s_k) < 2:
            raise ParameterError("knots_s and knots_k must be 1-D sequences of equal length >= 2")
        if s_k[0] != 0 or not (s_k.diff() > 0).all():
            raise ParameterError("knots_s must start at 0 and increase strictly")
        if not ds > 0:
            raise ParameterError(f"ds must be > 0, got {ds}")
        length = float(s_k[-1])
        n = max(2, math.ceil(length / ds))
        s = torch.linspace(0.0, length, n + 1, dtype=torch.float64)
        sub = 8  # Simpson sub-intervals per table interval (even)
        fine = torch.linspace(0.0, length, n * sub + 1, dtype=torch.float64)
        phi_f = heading + _integral_piecewise_linear(s_k, k_k, fine)
        h = length / (n * sub)
        w = torch.ones(sub + 1, dtype=torch.float64)
        w[1:-1:2], w[2:-1:2] = 4.0, 2.0
        cs = torch.stack((torch.cos(phi_f), torch.sin(phi_f)), -1)
        seg = cs[:-1].reshape(n, sub, 2)
        seg = torch.cat((seg, cs[sub::sub].unsqueeze(1)), dim=1)
        dxy = (h / 3.0) * (w[None, :, None] * seg).sum(1)
        xy = torch.cat((torch.zeros(1, 2, dtype=torch.float64), dxy.cumsum(0)), 0)
        xy = xy + torch.as_tensor(start, dtype=torch.float64)
        phi = phi_f[::sub]
        k = _interp(s_k, k_k, s)
        return cls(s[:-1], xy[:-1], phi[:-1], k[:-1], length)._with_end(xy[-1], phi[-1])

    @classmethod
    def from_waypoints(cls, waypoints, ds: float = 0.1) -> Track:
        """Closed track through ``waypoints [P, 2]`` (m) by a periodic cubic spline.

        The spline is parametrized by chord length, re-parametrized by its true arclength
        and sampled at spacing ``ds``; angle and curvature come from its analytic
        derivatives, ``k = (x' y'' - y' x'') / |p'|^3``.

        Raises:
            ParameterError: Fewer than 3 waypoints, or repeated consecutive waypoints.
        """
        from scipy.interpolate import CubicSpline

        pts = np.asarray(waypoints, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
            raise ParameterError("waypoints must be a [P >= 3, 2] array of positions")
        closed = np.concatenate((pts, pts[:1]), 0)
        chord = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        if (chord <= 0).any():
            raise ParameterError("waypoints must not repeat consecutively")
        u = np.concatenate(([0.0], np.cumsum(chord)))
        spline = CubicSpline(u, closed, bc_type="periodic")
        fine = np.linspace(0.0, u[-1], 64 * len(pts) * 8 + 1)
        speed = np.linalg.norm(spline(fine, 1), axis=1)
        arc = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(fine))))
        length = float(arc[-1])
        n = max(3, math.ceil(length / ds))
        s = np.linspace(0.0, length, n + 1)
        u_s = np.interp(s, arc, fine)
        xy, d1, d2 = spline(u_s), spline(u_s, 1), spline(u_s, 2)
        phi = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
        k = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
        t = partial(torch.as_tensor, dtype=torch.float64)
        return cls(t(s[:-1]), t(xy[:-1]), t(phi[:-1]), t(k[:-1]), length)._with_end(
            t(xy[-1]), phi[-1])

    def _with_end(self, end_xy, end_phi):
        self.end_xy, self.end_phi = end_xy, float(end_phi)
        return self

    def mirror(self) -> Track:
        """The mirror image ``Y -> -Y``: the same arclengths, angle and curvature negated.

        A clockwise loop's mirror runs counter-clockwise. A car symmetric about its
        centre line (the nominal model and both plants) drives the mirror image with its
        states ``beta, r`` and steering ``delta`` negated, the same lateral error magnitude.
        """
        flip = torch.tensor([1.0, -1.0], dtype=self.xy.dtype)
        return Track(self.s, self.xy * flip, -self.phi, -self.k, self.length,
                     not self.mirrored)._with_end(self.end_xy * flip, -self.end_phi)

    @property
    def total_turn(self) -> float:
        """Path-angle change over one lap in rad (``2 pi`` for a simple left-hand loop)."""
        return self.end_phi - float(self.phi[0])

    def closure_error(self) -> tuple[float, float]:
        """``(position gap in m, heading gap in rad mod 2 pi)`` between the end and the start."""
        gap = float((self.end_xy - self.xy[0]).norm())
        turn = self.total_turn
        return gap, abs(turn - 2 * math.pi * round(turn / (2 * math.pi)))

    def tightest_point(self) -> float:
        """Arclength in m of the middle of the first arc of maximal curvature."""
        tight = (self.k >= self.k.max() - 1e-9).nonzero().flatten()
        breaks = (tight.diff() > 1).nonzero().flatten()
        first = tight if len(breaks) == 0 else tight[: int(breaks[0]) + 1]
        return float(self.s[first].mean())

    def at(self, s: torch.Tensor):
        """Path position ``[*, 2]``, angle ``[*]`` and curvature ``[*]`` at arclength ``s`` (m).

        ``s`` may be any real number; it wraps modulo the length.
        """
        if self._as_set is None:
            self._as_set = TrackSet([self])
        return self._as_set.lookup(torch.zeros_like(s, dtype=torch.long), s)


class TrackSet:
    """A batch of closed tracks of any lengths, one per row (scenario) of a batch.

    The tracks' tables are padded to the longest (``[T, M]``); ``rows`` maps each row to
    its track, so scenarios that share a track share its table. Its methods are the
    per-row versions of :class:`Track`'s: ``s`` arguments are ``[rows, *]``.

    Args:
        tracks: ``T`` tracks.
        rows: ``[rows]`` long index into ``tracks`` (default: one row per track).

    Attributes:
        length: ``[rows]`` lap length of each row's track in m.
    """

    def __init__(self, tracks, rows: torch.Tensor | None = None):
        self.tracks = list(tracks)
        self.rows = torch.arange(len(self.tracks)) if rows is None else rows.clone()
        count = torch.tensor([len(t.s) for t in self.tracks])
        M = int(count.max())

        def padded(name, *tail):
            table = torch.zeros(len(self.tracks), M, *tail, dtype=torch.float64)
            for i, t in enumerate(self.tracks):
                table[i, : len(t.s)] = getattr(t, name)
            return table

        self.s, self.xy = padded("s"), padded("xy", 2)
        self.phi, self.k = padded("phi"), padded("k")
        self.count = count
        self.ds = torch.tensor([t.ds for t in self.tracks], dtype=torch.float64)
        self.track_length = torch.tensor([t.length for t in self.tracks], dtype=torch.float64)
        self.end_xy = torch.stack([t.end_xy for t in self.tracks])
        self.end_phi = torch.tensor([t.end_phi for t in self.tracks], dtype=torch.float64)
        self.turn = self.end_phi - self.phi[:, 0]
        self.length = self.track_length[self.rows]
        # segment j runs from point j to point j + 1 (the end point after the last)
        nxt = torch.cat((self.xy[:, 1:], self.xy[:, :1]), 1)
        nxt[torch.arange(len(self.tracks)), count - 1] = self.end_xy
        self.segments = nxt - self.xy                                   # [T, M, 2]
        self.padding = torch.arange(M)[None] >= count[:, None]          # [T, M]

    def __len__(self) -> int:
        return len(self.rows)

    def lookup(self, track: torch.Tensor, s: torch.Tensor):
        """Position, angle and curvature of tracks ``track`` (long, shaped like ``s``) at ``s``."""
        s = s.to(torch.float64)
        length, ds = self.track_length[track], self.ds[track]
        sw = torch.remainder(s, length)
        count = self.count[track]
        idx = torch.minimum((sw / ds).floor().long().clamp(min=0), count - 1)
        nxt = idx + 1
        wraps = nxt == count
        nxt = torch.where(wraps, torch.zeros_like(nxt), nxt)
        t = (sw - self.s[track, idx]) / ds
        xy_next = torch.where(wraps[..., None], self.end_xy[track], self.xy[track, nxt])
        phi_next = torch.where(wraps, self.end_phi[track], self.phi[track, nxt])
        laps = torch.floor(s / length)
        xy = (1 - t[..., None]) * self.xy[track, idx] + t[..., None] * xy_next
        phi = (1 - t) * self.phi[track, idx] + t * phi_next + laps * self.turn[track]
        k = (1 - t) * self.k[track, idx] + t * self.k[track, nxt]
        return xy, phi, k

    def at(self, s: torch.Tensor):
        """Each row's position ``[rows, *, 2]``, angle and curvature ``[rows, *]`` at ``s``."""
        track = self.rows.reshape(-1, *([1] * (s.ndim - 1))).expand(s.shape)
        return self.lookup(track, s)

    def tightest_point(self) -> torch.Tensor:
        """``[rows]`` arclength of each row's :meth:`Track.tightest_point` in m."""
        points = torch.tensor([t.tightest_point() for t in self.tracks], dtype=torch.float64)
        return points[self.rows]

    def select(self, rows: torch.Tensor) -> TrackSet:
        """The rows ``rows`` (long)."""
        return TrackSet(self.tracks, self.rows[rows])


DEFAULT_TRANSITION = 40.0
"""Clothoid length in m of :func:`clothoid_track` where the radii leave room for it."""

MIN_WIDE_ARC = 1.0
"""Shortest ``r_max`` arc in m that an automatic transition length leaves."""


def clothoid_track(r_min: float = 20.0, r_max: float = 45.0, transition: float | None = None,
                   tight_arc: float = 4.0, ds: float = 0.1) -> Track:
    """The default closed clothoid track (radius between ``r_min`` and ``r_max``, left turns).

    One half: clothoid ``1/r_max -> 1/r_min`` over ``transition`` m, arc of radius ``r_min``
    over ``tight_arc`` m, clothoid back over ``transition`` m, then an arc of radius ``r_max``
    whose length makes the half turn by exactly ``pi``. The second half repeats the first,
    so the track is point-symmetric and closes.

    ``transition = None`` (automatic): :data:`DEFAULT_TRANSITION` (40 m) where the half
    still turns by less than ``pi`` with a wide arc of at least :data:`MIN_WIDE_ARC`, else
    the longest clothoids that leave that wide arc (tighter ranges, e.g. ``r_min = 15`` or
    ``r_max = 30`` m, would turn by more than ``pi`` in 40 m clothoids).

    Raises:
        ParameterError: The radii are not ``0 < r_min <= r_max``, ``transition`` is not
            positive or ``tight_arc`` negative, or the tight part alone (with the given
            ``transition``) already turns by more than ``pi``.
    """
    if not (0 < r_min <= r_max):
        raise ParameterError(f"need 0 < r_min <= r_max, got r_min={r_min}, r_max={r_max}")
    if not tight_arc >= 0 or (transition is not None and not transition > 0):
        raise ParameterError(f"need transition > 0 and tight_arc >= 0 (m), got "
                             f"transition={transition}, tight_arc={tight_arc}")
    k_lo, k_hi = 1.0 / r_max, 1.0 / r_min
    if transition is None:
        room = math.pi - MIN_WIDE_ARC * k_lo - tight_arc * k_hi
        transition = min(DEFAULT_TRANSITION, room / (k_lo + k_hi))
        if transition <= 0:
            raise ParameterError(f"tight_arc = {tight_arc} m of radius {r_min} m alone turns "
                                 "by more than pi: shorten it")
    turned = transition * (k_lo + k_hi) + tight_arc * k_hi
    if turned >= math.pi:
        raise ParameterError("transition and tight_arc turn by more than pi: shorten them")
    wide_arc = (math.pi - turned) / k_lo
    arc = [transition + tight_arc] if tight_arc > 0 else []     # no arc: the clothoids meet
    half = [0.0, transition, *arc, 2 * transition + tight_arc,
            2 * transition + tight_arc + wide_arc]
    h = half[-1]
    knots_s = half + [h + v for v in half[1:]]
    half_k = [k_lo, k_hi, *([k_hi] if arc else []), k_lo, k_lo]
    knots_k = half_k + half_k[1:]
    return Track.from_curvature(knots_s, knots_k, ds=ds)


def _integral_piecewise_linear(xk, yk, x):
    """Exact integral from ``xk[0]`` to ``x`` of the piecewise-linear function through knots."""
    seg_area = 0.5 * (yk[1:] + yk[:-1]) * xk.diff()
    cum = torch.cat((torch.zeros(1, dtype=xk.dtype), seg_area.cumsum(0)))
    i = torch.clamp(torch.searchsorted(xk, x, right=True) - 1, 0, len(xk) - 2)
    t = x - xk[i]
    slope = (yk[i + 1] - yk[i]) / (xk[i + 1] - xk[i])
    return cum[i] + yk[i] * t + 0.5 * slope * t * t


def _interp(xk, yk, x):
    """Piecewise-linear interpolation of knots ``(xk, yk)`` at ``x`` (clamped at the ends)."""
    i = torch.clamp(torch.searchsorted(xk, x, right=True) - 1, 0, len(xk) - 2)
    t = ((x - xk[i]) / (xk[i + 1] - xk[i])).clamp(0.0, 1.0)
    return yk[i] + t * (yk[i + 1] - yk[i])
