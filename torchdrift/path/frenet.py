"""Frenet projection of a batch of poses onto a :class:`~torchdrift.path.track.Track`
(or, row by row, onto the tracks of a :class:`~torchdrift.path.track.TrackSet`).

For a position ``p`` the nearest table segment ``[q_i, q_{i+1}]`` gives the foot point
``q = q_i + t (q_{i+1} - q_i)``, the progress ``s = s_i + t ds``, the path angle
``phi_p`` and curvature ``k_p`` (interpolated), and the signed lateral error
``e = n(phi_p) . (p - q)`` with ``n = [-sin phi_p, cos phi_p]`` (positive: left of the path).
The search is global (any start point works), or, given the previous progress, over the
segments within :data:`SEARCH_WINDOW` of it (what :class:`FrenetTracker` does every step:
a batch of ``B`` tracks of ``M`` points costs ``B x M`` distances globally); a row whose
nearest segment lies at the window's edge is searched globally. :class:`FrenetTracker`
unwraps the progress across the start line and counts laps.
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


SEARCH_WINDOW = 10.0
"""Half-width in m of the segments searched about a given previous progress."""


def _nearest_segment(tracks: TrackSet, p: torch.Tensor, segments: torch.Tensor | None):
    """Progress ``[B]`` of the nearest foot point on the table segments ``segments [B, W]``
    (``None``: all of each row's track), and ``[B]`` whether it is the first or last."""
    rows = tracks.rows
    if segments is None:
        table, seg = tracks.xy[rows], tracks.segments[rows]             # [B, M, 2]
        padding = tracks.padding[rows]
    else:
        table, seg = tracks.xy[rows[:, None], segments], tracks.segments[rows[:, None], segments]
        padding = None
    seg_len2 = (seg * seg).sum(-1).clamp(min=1e-300)
    t = (((p[:, None, :] - table) * seg).sum(-1) / seg_len2).clamp(0.0, 1.0)
    dist2 = ((p[:, None, :] - table - t[..., None] * seg) ** 2).sum(-1)
    if padding is not None:
        dist2 = dist2.masked_fill(padding, math.inf)
    j = dist2.argmin(dim=1)
    i = j if segments is None else segments.gather(1, j[:, None])[:, 0]
    s = tracks.s[rows, i] + t.gather(1, j[:, None])[:, 0] * tracks.ds[rows]
    return s, (j == 0) | (j == dist2.shape[1] - 1)


def project(track: Track | TrackSet, xy: torch.Tensor,
            near: torch.Tensor | None = None) -> FrenetState:
    """Project positions ``xy [B, 2]`` (m) onto ``track`` (one for all, or a row's own).

    ``near``: optional ``[B]`` progress in m close to the answer (the previous step's):
    only the segments within :data:`SEARCH_WINDOW` of it are searched, and a row whose
    nearest one lies at the window's edge globally. Without it the search is global.

    Raises:
        ShapeError: ``xy`` is not ``[B, 2]``, or not one row per track of a ``TrackSet``.
    """
    require_last_dim("xy", xy, 2)
    tracks = as_track_set(track, len(xy))
    if len(tracks) != len(xy):
        raise ShapeError(f"xy has {len(xy)} rows for a TrackSet of {len(tracks)}")
    p = xy.to(torch.float64)
    rows = tracks.rows
    if near is None:
        s, _ = _nearest_segment(tracks, p, None)
    else:
        ds, count = tracks.ds[rows], tracks.count[rows]
        half = math.ceil(SEARCH_WINDOW / float(tracks.ds.min()))
        start = torch.remainder(near.to(torch.float64), tracks.length) / ds
        offsets = torch.arange(-half, half + 1, device=p.device)
        segments = torch.remainder(start.floor().long()[:, None] + offsets, count[:, None])
        s, at_edge = _nearest_segment(tracks, p, segments)
        if bool(at_edge.any()):
            edge = at_edge.nonzero()[:, 0]
            s[edge] = _nearest_segment(tracks.select(edge), p[edge], None)[0]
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
        """Project ``xy [B, 2]`` and advance the unwrapped distance (moves < L/2 per call;
        the search starts about the previous progress, :func:`project`)."""
        state = project(self.track, xy, near=self._s_prev)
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
