"""Distance-based data dictionary (paper Sec. III-B; Kabzan et al. 2019, Hewing et al. 2019).

Each scenario keeps at most ``capacity`` points ``(z, y)``; the three output GPs of the
scenario share them. Distances are Euclidean in the GP's normalized input space. The
rule for an offered point ``p`` with nearest-member distance ``d_p``:

1. non-finite points and points closer than ``min_distance`` to a member are rejected
   (no duplicates);
2. while the dictionary is not full, ``p`` is added;
3. when full, let ``(i, j)`` be the closest pair of members (distance ``d_min``) and ``i``
   the one of them with the smaller distance to its second-nearest member. ``p``
   replaces ``i`` only if ``d_p > d_min`` and ``p``'s nearest member after removing
   ``i`` is farther than ``d_min``: the smallest pairwise distance never decreases,
   so the set spreads out over the visited region.

Everything is batched over scenarios (one Python loop over offered points, none over
scenarios) and deterministic for the same stream; for ``float64`` CPU tensors the whole
stream runs in one compiled call (numba, :func:`_offer_stream`: the same rule point by
point, the members' pairwise distances kept up to date instead of recomputed), with the
torch loop as its fallback.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchdrift.dynamics.backends import numpy_ready, run_kernel
from torchdrift.errors import ParameterError, ShapeError

try:
    import numba
except ImportError:                                   # pragma: no cover - numba is a dependency
    numba = None


class DistanceDictionary:
    """Per-scenario dictionaries of at most ``capacity`` points.

    Args:
        num_scenarios: ``B``.
        capacity: Largest number of points per scenario (paper: 50).
        min_distance: Smallest admissible distance to a member (normalized units).
        dtype: Tensor dtype.

    Attributes:
        z: ``[B, capacity, 5]`` normalized inputs (rows past ``count`` are unused).
        y: ``[B, capacity, 3]`` targets (physical units).
        count: ``[B]`` number of points held.
    """

    def __init__(self, num_scenarios: int, capacity: int = 50, min_distance: float = 1e-6,
                 dtype=torch.float64):
        if not isinstance(capacity, int) or capacity < 2:
            raise ParameterError(f"dictionary capacity must be an int >= 2, got {capacity!r}")
        self.capacity, self.min_distance = capacity, min_distance
        self.z = torch.zeros(num_scenarios, capacity, 5, dtype=dtype)
        self.y = torch.zeros(num_scenarios, capacity, 3, dtype=dtype)
        self.count = torch.zeros(num_scenarios, dtype=torch.long)

    @property
    def num_scenarios(self) -> int:
        return self.z.shape[0]

    def state(self) -> dict[str, torch.Tensor]:
        return {"z": self.z.clone(), "y": self.y.clone(), "count": self.count.clone()}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        self.z, self.y, self.count = state["z"].clone(), state["y"].clone(), state["count"].clone()
        self.capacity = self.z.shape[1]

    def offer(self, z: torch.Tensor, y: torch.Tensor, valid: torch.Tensor | None = None) -> None:
        """Offer a stream of points, in order.

        Args:
            z: ``[B, T, 5]`` normalized inputs.
            y: ``[B, T, 3]`` targets.
            valid: Optional ``[B, T]`` mask of points that exist (e.g. a stopped scenario).
        """
        if z.ndim != 3 or z.shape[0] != self.num_scenarios or z.shape[-1] != 5:
            raise ShapeError(f"z must be [{self.num_scenarios}, T, 5], got {list(z.shape)}")
        if y.shape != (*z.shape[:-1], 3):
            raise ShapeError(f"y must be [B, T, 3], got {list(y.shape)}")
        z, y = z.to(self.z), y.to(self.y)
        valid = torch.ones(z.shape[:2], dtype=torch.bool) if valid is None else valid
        # only the scenarios with points to offer (a lap end of one scenario in a batch of
        # 64: one scenario's work); the rule acts per scenario
        rows = valid.any(1).nonzero().flatten()
        members, targets, count = self.z[rows], self.y[rows], self.count[rows]
        if not _compiled_offer(members, targets, count, z[rows], y[rows], valid[rows],
                               self.min_distance):
            for t in range(z.shape[1]):
                count = _offer_one(members, targets, count, z[rows, t], y[rows, t],
                                   valid[rows, t], self.min_distance)
        self.z[rows], self.y[rows], self.count[rows] = members, targets, count

    def padded(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(z, y)`` of shape ``[B, M, *]`` with ``M = max count``; shorter scenarios repeat
        their own points cyclically (exact GPs need one ``M`` per batch). A scenario that
        holds no point yet (its first lap is still running) gets the point ``z = 0, y = 0``:
        its GP predicts a zero residual until it has data of its own.
        """
        count = self.count.clamp(min=1)
        M = int(count.max())
        idx = torch.arange(M)[None, :] % count[:, None]                       # [B, M]
        rows = torch.arange(self.num_scenarios)[:, None]
        return self.z[rows, idx], self.y[rows, idx]


def _offer_one(z, y, count, p, q, valid, min_distance: float) -> torch.Tensor:
    """Offer one point per scenario, ``p [B, 5]``, ``q [B, 3]`` where ``valid [B]``, to the
    members ``z [B, C, 5]``, ``y [B, C, 3]`` (written in place) of which ``count [B]`` are
    held; returns the new counts."""
    B, C = count.shape[0], z.shape[1]
    rows = torch.arange(B)
    member = torch.arange(C)[None, :] < count[:, None]                          # [B, C]
    inf = torch.tensor(float("inf"), dtype=z.dtype)
    d_p = torch.where(member, (z - p[:, None]).norm(dim=-1), inf)               # [B, C]
    finite = torch.isfinite(p).all(-1) & torch.isfinite(q).all(-1)
    fresh = valid & finite & (d_p.min(1).values > min_distance)
    # not full: append
    append = fresh & (count < C)
    slot = count.clamp(max=C - 1)
    # full: the closest pair (i, j); replace i, the more crowded of the two
    pair = torch.cdist(z, z)
    pair = torch.where(member[:, :, None] & member[:, None, :], pair, inf)
    pair = pair + torch.diag_embed(torch.full((B, C), float("inf"), dtype=z.dtype))
    d_min, flat = pair.reshape(B, -1).min(1)
    i, j = flat // C, flat % C
    second = pair.sort(-1).values[:, :, 1]                                      # [B, C]
    victim = torch.where(second[rows, i] <= second[rows, j], i, j)
    d_without = d_p.clone()
    d_without[rows, victim] = inf
    replace = fresh & (count == C) & (d_p.min(1).values > d_min) & (
        d_without.min(1).values > d_min)
    target = torch.where(append, slot, victim)
    write = append | replace
    z[rows[write], target[write]] = p[write]
    y[rows[write], target[write]] = q[write]
    return count + append.long()


def _compiled_offer(z, y, count, p, q, valid, min_distance: float) -> bool:
    """The stream ``p [B, T, 5]``, ``q [B, T, 3]`` (where ``valid [B, T]``) offered to the
    members ``z``, ``y`` and ``count`` (as in :func:`_offer_one`, updated in place) in one
    compiled call; ``False`` where it does not apply (not ``float64`` CPU tensors, numba
    missing or unable), nothing changed then."""
    tensors = (z, y, p, q)
    if (_offer_kernel is None or any(t.dtype != torch.float64 for t in tensors)
            or not numpy_ready(*tensors, count, valid)):
        return False
    arrays = [np.ascontiguousarray(t.numpy()) for t in (z, y, count)]
    done = run_kernel(_offer_kernel, *arrays, np.ascontiguousarray(p.numpy()),
                      np.ascontiguousarray(q.numpy()), np.ascontiguousarray(valid.numpy()),
                      float(min_distance))
    if done is None:
        return False
    for tensor, array in zip((z, y, count), arrays, strict=True):
        tensor.copy_(torch.from_numpy(array))
    return True


def _distance(a, b):
    """Euclidean distance of two ``[5]`` points."""
    d2 = 0.0
    for k in range(a.shape[0]):
        d2 += (a[k] - b[k]) ** 2
    return math.sqrt(d2)


def _offer_stream(z, y, count, p, q, valid, min_distance):
    """The kernel of :func:`_compiled_offer`: the rule of the module docstring, point by
    point, for each scenario (ties broken as :func:`_offer_one` breaks them: the first
    closest pair in row-major order, the smaller index where second distances tie)."""
    B, C, T = z.shape[0], z.shape[1], p.shape[1]
    pair, d_p = np.empty((C, C)), np.empty(C)
    for b in range(B):
        n = count[b]
        pair[:] = np.inf
        for i in range(n):
            for j in range(i + 1, n):
                pair[i, j] = pair[j, i] = _distance(z[b, i], z[b, j])
        for t in range(T):
            if not valid[b, t] or not (np.isfinite(p[b, t]).all() and np.isfinite(q[b, t]).all()):
                continue
            nearest = np.inf
            for m in range(n):
                d_p[m] = _distance(z[b, m], p[b, t])
                nearest = min(nearest, d_p[m])
            if not nearest > min_distance:
                continue
            if n < C:
                target = n
                n += 1
            else:
                d_min, ii, jj = np.inf, 0, 0
                for i in range(C):
                    for j in range(C):
                        if pair[i, j] < d_min:
                            d_min, ii, jj = pair[i, j], i, j
                victim = ii if np.sort(pair[ii])[1] <= np.sort(pair[jj])[1] else jj
                without = np.inf
                for m in range(C):
                    if m != victim:
                        without = min(without, d_p[m])
                if not (nearest > d_min and without > d_min):
                    continue
                target = victim
            z[b, target], y[b, target] = p[b, t], q[b, t]
            for m in range(n):
                pair[target, m] = pair[m, target] = d_p[m] if m != target else np.inf
        count[b] = n
    return True


if numba is not None:
    _distance = numba.njit(cache=True, error_model="numpy")(_distance)
    _offer_kernel = numba.njit(cache=True, error_model="numpy")(_offer_stream)
else:                                                  # pragma: no cover
    _offer_kernel = None
