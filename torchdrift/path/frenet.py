"""Frenet projection of a batch of poses onto a :class:`~torchdrift.path.track.Track`
(or, row by row, onto the tracks of a :class:`~torchdrift.path.track.TrackSet`).

For a position ``p`` the nearest table segment ``[q_i, q_{i+1}]`` gives the foot point
``q = q_i + t (q_{i+1} - q_i)``, the progress ``s = s_i + t ds``, the path angle
``phi_p`` and curvature ``k_p`` (interpolated), and the signed lateral error
``e = n(phi_p) . (p - q)`` with ``n = [-sin phi_p, cos phi_p]`` (positive: left of the path).
The search is global (any start point works); :class:`FrenetTracker` unwraps the
progress across the start line and counts laps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from torchdrift._checks import require_last_dim
from torchdrift.errors import ShapeError
from torchdrift.path.track import Track, TrackSet


@dataclass
class FrenetState:
    """Projection of ``B`` positions.

    Attributes:
        s: ``[B]`` progress along the lap in m, in ``[0, L)``.
        e: ``[B]`` signed lateral error in m (positive: left of the path).
        phi_p: ``[B]`` path angle in rad at the foot point, wrapped to ``(-pi, pi]``.
        k_p: ``[B]`` path curvature in 1/m at the foot point.
    """

    s: torch.Tensor
    e: torch.Tensor
    phi_p: torch.Tensor
    k_p: torch.Tensor


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Angle wrapped to ``(-pi, pi]``."""
    return math.pi - torch.remainder(math.pi - angle, 2 * math.pi)


def project(track: Track | TrackSet, xy: torch.Tensor) -> FrenetState:
    """Project positions ``xy [B, 2]`` (m) onto ``track`` (one for all, or a row's own).

    Raises:
        ShapeError: ``xy`` is not ``[B, 2]``, or not one row per track of a ``TrackSet``.
    """
    require_last_dim("xy", xy, 2)
    tracks = as_track_set(track, len(xy))
    if len(tracks) != len(xy):
        raise ShapeError(f"xy has {len(xy)} rows for a TrackSet of {len(tracks)}")
    p = xy.to(torch.float64)
    rows = tracks.rows
    table, seg = tracks.xy[rows], tracks.segments[rows]             # [B, M, 2]
    seg_len2 = (seg * seg).sum(-1).clamp(min=1e-300)
    rel = p[:, None, :] - table
    t = ((rel * seg).sum(-1) / seg_len2).clamp(0.0, 1.0)
    foot = table + t[..., None] * seg
    dist2 = ((p[:, None, :] - foot) ** 2).sum(-1).masked_fill(tracks.padding[rows], math.inf)
    i = dist2.argmin(dim=1)
    s = tracks.s[rows, i] + t.gather(1, i[:, None])[:, 0] * tracks.ds[rows]
    # Newton steps on the interpolated path for the foot point where p - q is normal to
    # the path (not to the chord): ds = t.(p - q) / (1 - k e).
    for _ in range(3):
        foot_xy, phi_p, k_p = tracks.at(s)
        d = p - foot_xy
        tangent = torch.stack((torch.cos(phi_p), torch.sin(phi_p)), -1)
        normal = torch.stack((-torch.sin(phi_p), torch.cos(phi_p)), -1)
        s = s + (d * tangent).sum(-1) / (1 - k_p * (d * normal).sum(-1)).clamp(min=0.1)
    foot_xy, phi_p, k_p = tracks.at(s)
    normal = torch.stack((-torch.sin(phi_p), torch.cos(phi_p)), -1)
    e = ((p - foot_xy) * normal).sum(-1)
    s = torch.remainder(s, tracks.length)
    return FrenetState(s=s.to(xy.dtype), e=e.to(xy.dtype), phi_p=wrap_angle(phi_p).to(xy.dtype),
                       k_p=k_p.to(xy.dtype))


def as_track_set(track: Track | TrackSet, rows: int) -> TrackSet:
    """``track`` itself, or one ``Track`` shared by ``rows`` rows."""
    if isinstance(track, TrackSet):
        return track
    return TrackSet([track], torch.zeros(rows, dtype=torch.long))


class FrenetTracker:
    """Stateful projection that unwraps progress over laps for a batch of vehicles.

    Args:
        track: The reference path of all rows, or each row's own (a ``TrackSet``).
        xy0: ``[B, 2]`` start positions (anywhere on or near the track).

    Attributes:
        distance: ``[B]`` distance travelled along the path since the start in m
            (negative when driving backwards).
    """

    def __init__(self, track: Track | TrackSet, xy0: torch.Tensor):
        self.track = as_track_set(track, len(xy0))
        first = project(self.track, xy0)
        self._s_prev = first.s
        self.distance = torch.zeros_like(first.s)
        self.last = first

    def update(self, xy: torch.Tensor) -> FrenetState:
        """Project ``xy [B, 2]`` and advance the unwrapped distance (moves < L/2 per call)."""
        state = project(self.track, xy)
        L = self.track.length
        ds = torch.remainder(state.s - self._s_prev + L / 2, L) - L / 2
        self.distance = self.distance + ds
        self._s_prev = state.s
        self.last = state
        return state

    @property
    def laps(self) -> torch.Tensor:
        """``[B]`` completed laps (integer-valued tensor)."""
        return torch.floor(self.distance / self.track.length)
