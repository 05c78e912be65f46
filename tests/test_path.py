import math

import numpy as np
import pytest
import torch
from conftest import random_drift_states

from torchdrift.dynamics.belief import BeliefDynamics
from torchdrift.dynamics.path_errors import PathErrorDynamics, PathPreview, path_error_step
from torchdrift.dynamics.plant import make_plant
from torchdrift.errors import ParameterError, ShapeError
from torchdrift.path import FrenetTracker, LookAheadPID, PathTrackingParams, Track, clothoid_track
from torchdrift.path.frenet import SEARCH_WINDOW, project
from torchdrift.path.lap_learning import PROBE, CurvatureGainLearner
from torchdrift.path.track import MIN_WIDE_ARC, TrackSet
from torchdrift.path.tracking import (
    braking_curvature,
    curvature_ahead,
    curvature_bounds,
    grip_turn,
    look_ahead_error,
    path_preview,
    reference_curvature,
)


def test_default_track_closes_and_spans_the_paper_radii():
    track = clothoid_track()
    gap, heading = track.closure_error()
    assert gap < 0.01 and heading < 1e-6
    assert track.total_turn == pytest.approx(2 * math.pi, abs=1e-9)
    radius = 1 / track.k
    assert float(radius.min()) == pytest.approx(20.0, abs=1e-6)
    assert float(radius.max()) == pytest.approx(45.0, abs=1e-6)
    assert (track.k > 0).all()  # always turning left: the drift direction of delta_eq < 0


def test_user_curvature_profile_track_matches_a_circle():
    R = 25.0
    L = 2 * math.pi * R
    track = Track.from_curvature([0.0, L], [1 / R, 1 / R], ds=0.05)
    gap, heading = track.closure_error()
    assert gap < 1e-6 and heading < 1e-12
    dist = (track.xy - torch.tensor([0.0, R])).norm(dim=-1)
    torch.testing.assert_close(dist, torch.full_like(dist, R), rtol=0, atol=1e-9)


def test_waypoint_track_recovers_circle_curvature():
    th = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    track = Track.from_waypoints(np.stack((30 * np.cos(th), 30 * np.sin(th)), 1))
    assert track.length == pytest.approx(2 * math.pi * 30, rel=1e-4)
    torch.testing.assert_close(track.k, torch.full_like(track.k, 1 / 30), rtol=2e-3, atol=0)
    assert track.closure_error()[0] < 0.01
    # clockwise, the same circle upside down: its mirror image is the circle again
    clockwise = Track.from_waypoints(np.stack((30 * np.cos(th), -30 * np.sin(th)), 1))
    assert clockwise.total_turn == pytest.approx(-2 * math.pi) and not clockwise.mirrored
    mirror = clockwise.mirror()
    assert mirror.mirrored and mirror.total_turn == pytest.approx(2 * math.pi)
    for name in ("s", "xy", "phi", "k", "end_xy"):
        torch.testing.assert_close(getattr(mirror, name), getattr(track, name))
    assert not mirror.mirror().mirrored


def test_frenet_projection_round_trip():
    track = clothoid_track()
    g = torch.Generator().manual_seed(0)
    s = torch.rand(200, generator=g) * track.length
    e = (torch.rand(200, generator=g) - 0.5) * 8
    xy, phi, _ = track.at(s)
    normal = torch.stack((-torch.sin(phi), torch.cos(phi)), -1)
    fs = project(track, xy + e[:, None] * normal)
    ds = torch.remainder(fs.s - s + track.length / 2, track.length) - track.length / 2
    assert ds.abs().max() < 1e-4
    assert (fs.e - e).abs().max() < 1e-6


def test_projection_near_the_previous_progress_equals_the_global_one():
    # Two tracks row by row (the clothoid one and a 40-point ellipse); the progress guess
    # within a few m of the answer (one step's travel), across the start line too.
    th = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    tracks = TrackSet([clothoid_track(), Track.from_waypoints(np.stack(
        (30 * np.cos(th), 20 * np.sin(th)), 1))], torch.tensor([0, 1] * 100))
    g = torch.Generator().manual_seed(1)
    s = torch.rand(200, generator=g) * tracks.length
    xy, phi, _ = tracks.at(s)
    normal = torch.stack((-torch.sin(phi), torch.cos(phi)), -1)
    xy = xy + ((torch.rand(200, generator=g) - 0.5) * 6)[:, None] * normal
    near = s + (torch.rand(200, generator=g) - 0.5) * 6
    everywhere, windowed = project(tracks, xy), project(tracks, xy, near=near)
    for field in ("s", "e", "phi_p", "k_p"):
        torch.testing.assert_close(getattr(windowed, field), getattr(everywhere, field),
                                   rtol=0, atol=1e-12)
    # a guess further off than the window finds the nearest segment at the window's edge,
    # and that row is searched globally
    far = project(tracks, xy, near=s + 2 * SEARCH_WINDOW)
    torch.testing.assert_close(far.s, everywhere.s, rtol=0, atol=1e-12)


def test_tracker_unwraps_and_counts_laps_from_any_start():
    track = clothoid_track()
    start = torch.tensor([150.0, 10.0])
    tracker = FrenetTracker(track, track.at(start)[0])
    for step in range(1, 260):
        tracker.update(track.at(start + step * 2.0)[0])
    torch.testing.assert_close(tracker.distance, torch.full((2,), 259 * 2.0), rtol=0, atol=1e-3)
    assert tracker.laps.tolist() == [math.floor(518 / track.length)] * 2


def test_look_ahead_error_and_pid_sign():
    track = clothoid_track()
    xy, phi, _ = track.at(torch.tensor([10.0]))
    fs = project(track, xy + 1.0 * torch.stack((-torch.sin(phi), torch.cos(phi)), -1))
    beta = torch.tensor([-0.4])
    psi = phi - beta + 0.05  # course 0.05 rad to the left of the path
    e_la = look_ahead_error(fs, psi, beta, 30.0)
    assert float(e_la) == pytest.approx(1.0 + 30 * math.sin(0.05), abs=1e-6)
    pid = LookAheadPID(PathTrackingParams(), batch_shape=(1,))
    assert float(pid(e_la, 0.1)) < 0  # left of the path: turn less


def test_pid_anti_windup_freezes_the_integrator_in_saturation():
    pid = LookAheadPID(PathTrackingParams(kp=0.01, ki=0.01, dk_max=0.005))
    for _ in range(100):
        dk = pid(torch.tensor([5.0]), 0.1)
    assert float(dk) == pytest.approx(-0.005)
    assert float(pid.integral) < 0.6  # not 100 * 0.5 = 50
    for _ in range(3):
        dk = pid(torch.tensor([-0.2]), 0.1)
    assert float(dk) > 0  # recovers at once when the error flips


def test_bad_track_inputs():
    with pytest.raises(ParameterError):
        clothoid_track(r_min=50, r_max=20)
    with pytest.raises(ParameterError):
        Track.from_curvature([0.0, 5.0, 3.0], [0.1, 0.1, 0.1])
    with pytest.raises(ParameterError):
        Track.from_waypoints([[0.0, 0.0], [1.0, 0.0]])
    with pytest.raises(ParameterError, match="dk_max"):
        PathTrackingParams(dk_max=0.0)


def test_automatic_transition_fits_tighter_radius_ranges():
    # The default range keeps its 40 m clothoids (the same track point for point) ...
    default = clothoid_track()
    assert torch.equal(default.k, clothoid_track(transition=40.0).k)
    # ... a range where 40 m clothoids would turn the half by more than pi gets the
    # longest ones that leave a 1 m wide arc: the track still closes and spans the radii.
    with pytest.raises(ParameterError, match="more than pi"):
        clothoid_track(15.0, 30.0, transition=40.0)
    track = clothoid_track(15.0, 30.0)
    assert float(track.total_turn) == pytest.approx(2 * math.pi, abs=1e-9)
    assert float(track.k.max()) == pytest.approx(1 / 15.0)
    assert float(track.k.min()) == pytest.approx(1 / 30.0)
    wide = float((track.k - 1 / 30.0).abs().lt(1e-9).sum()) * track.ds
    assert wide == pytest.approx(2 * MIN_WIDE_ARC, abs=2 * track.ds + 1e-9)  # two halves
    with pytest.raises(ParameterError, match="tight_arc"):
        clothoid_track(5.0, 30.0, tight_arc=20.0)
    # no tight arc at all: the clothoids meet at r_min, the track still closes
    pure = clothoid_track(tight_arc=0.0)
    assert float(pure.total_turn) == pytest.approx(2 * math.pi, abs=1e-9)
    assert max(pure.closure_error()) < 1e-6
    for bad in ({"tight_arc": -1.0}, {"transition": 0.0}):
        with pytest.raises(ParameterError, match="need transition > 0"):
            clothoid_track(**bad)


def test_tightest_point_is_the_middle_of_the_first_tight_arc():
    # Two tight arcs (s = 40..44 and half + 40..44): the start is the first one's middle,
    # not the mean over both (which falls on the wide arc).
    track = clothoid_track(20.0, 45.0, transition=40.0, tight_arc=4.0)
    s0 = track.tightest_point()
    assert 40.0 < s0 < 44.0
    assert float(track.at(torch.tensor([s0]))[2]) == pytest.approx(1 / 20.0)


def test_curvature_ahead_reads_the_track_ahead():
    track = clothoid_track(20.0, 45.0, transition=40.0, tight_arc=4.0)
    # Foot point at the end of the first clothoid (k = 1/20), speed 10 m/s: 0 s ahead is
    # the foot point, 1 s ahead 6 m past the 4 m tight arc, on the clothoid back to 1/45.
    fr = project(track, track.at(torch.tensor([40.0]))[0])
    k = curvature_ahead(track, fr, torch.tensor([10.0]), torch.tensor([0.0, 1.0]))
    assert k.shape == (1, 2)
    assert float(k[0, 0]) == pytest.approx(1 / 20.0, abs=1e-3)
    assert float(k[0, 1]) == pytest.approx(1 / 20.0 + (1 / 45.0 - 1 / 20.0) * 6.0 / 40.0,
                                           abs=1e-3)
    with pytest.raises(ParameterError):
        PathTrackingParams(curvature_preview=-1.0)


def _preview_of(track, state, plant, distance, horizon_time=2.0):
    meas = plant.measure(state)
    fr = project(track, meas.pose[:, :2])
    return path_preview(track, fr, distance, meas.pose[:, 2], meas.x[:, 1], meas.x[:, 0],
                        horizon_time)


def test_path_error_step_follows_the_plant_along_a_clothoid_track():
    # The plant drives 1 s of a drift through a clothoid (curvature changing); the path
    # errors predicted step by step from its measured [V, beta, r] match the projections of
    # its true pose (to the Euler-midpoint error of 0.1 s steps).
    track = clothoid_track(20.0, 45.0, transition=40.0, tight_arc=4.0)
    plant = make_plant("force", mu=torch.tensor([1.0]))
    s0 = torch.tensor([38.0])
    xy, phi, _ = track.at(s0)
    x0 = torch.tensor([[13.0, -0.45, 0.62]])
    state = plant.initial_state(x0, torch.cat((xy + torch.tensor([[0.0, 0.6]]),
                                              (phi + 0.45 + 0.05)[:, None]), -1),
                                u0=torch.tensor([[-0.33, 3000.0]]))
    preview = _preview_of(track, state, plant, s0)
    s_start = project(track, plant.measure(state).pose[:, :2]).s[0]
    errors = preview.errors[0].unbind()
    dt = 0.1
    for _ in range(10):
        x = plant.measure(state).x
        state = plant.step(state, torch.tensor([[-0.33, 3000.0]]), dt)
        x_next = plant.measure(state).x
        errors = path_error_step(x[0].unbind(), x_next[0].unbind(), errors,
                                 lambda s: preview.select([0]).curvature_at(s[None])[0], dt)
    truth = _preview_of(track, state, plant, s0).errors[0]
    true_s = project(track, plant.measure(state).pose[:, :2]).s[0]
    assert abs(float(errors[0] - truth[0])) < 0.05                 # lateral error, m
    assert abs(float(errors[1] - truth[1])) < 0.01                 # course error, rad
    assert abs(float(errors[2] - s0[0]) - float(true_s - s_start)) < 0.05  # distance, m
    assert float(true_s - s_start) > 10.0                          # it did drive the bend


JET_PATHS = ["fused", "compiled", "numpy", "torch"]


def _path_jets_through(path: str, monkeypatch):
    """Make the path-error jets run ``path``: the one compiled pass over ``z`` (with no
    learned residual), the compiled path jets chained with the belief's, NumPy's array jets
    or torch's."""
    from torchdrift.dynamics import compiled

    if path != "fused":
        monkeypatch.setattr(compiled, "path_linearization", lambda *args: None)
    if path not in ("fused", "compiled"):
        monkeypatch.setattr(compiled, "path_jets", lambda *args: None)
    if path == "torch":
        monkeypatch.setattr(PathErrorDynamics, "numpy_ready", lambda self, *tensors: False)


@pytest.mark.parametrize("path", JET_PATHS)
def test_path_error_jacobians_match_autograd(path, monkeypatch):
    _path_jets_through(path, monkeypatch)
    g = torch.Generator().manual_seed(3)
    B, T, G = 3, 4, 12
    preview = PathPreview(curvature=0.02 + 0.03 * torch.rand(B, G, generator=g),
                          spacing=torch.tensor([2.0, 3.0, 4.0]),
                          origin=torch.tensor([100.0, 5.0, 0.0]), errors=torch.zeros(B, 3))
    dyn = PathErrorDynamics(BeliefDynamics(), preview)
    x, u = random_drift_states(B * T, g)
    xbar = torch.cat((x, 0.01 * torch.rand(B * T, 3, generator=g),
                      torch.randn(B * T, 1, generator=g),
                      0.1 * torch.randn(B * T, 1, generator=g),
                      3.3 + 20 * torch.rand(B * T, 1, generator=g)), -1).reshape(B, T, 9)
    xbar[..., 8] += preview.origin[:, None]
    u = u.reshape(B, T, 2)
    from torchdrift.dynamics import compiled

    q = torch.cat((xbar[..., :3], xbar[..., :3], xbar[..., 6:]), -1)
    assert ((compiled.path_jets(preview, dyn.dt, q, False) is not None)
            == (path in ("fused", "compiled")))
    assert (compiled.path_linearization(dyn, xbar, u, None) is not None) == (path == "fused")
    A, Bm = dyn.linearize(xbar, u)
    z = torch.cat((xbar, u), -1)
    J = torch.autograd.functional.jacobian(
        lambda z: dyn.step(z[..., :9], z[..., 9:]).sum((0, 1)), z).permute(1, 2, 0, 3)
    torch.testing.assert_close(A, J[..., :9], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(Bm, J[..., 9:], rtol=1e-10, atol=1e-12)
    # the mean and variance rows are the belief dynamics' own
    A6, B6 = BeliefDynamics().linearize(xbar[..., :6], u)
    torch.testing.assert_close(A[..., :6, :6], A6)
    torch.testing.assert_close(Bm[..., :6, :], B6)


def test_path_preview_curvature_interpolates_and_holds_past_the_table():
    preview = PathPreview(curvature=torch.tensor([[0.0, 0.1, 0.3]]), spacing=torch.tensor([2.0]),
                          origin=torch.tensor([10.0]), errors=torch.zeros(1, 3))
    k = preview.curvature_at(torch.tensor([[10.0, 11.0, 13.0, 14.0, 30.0, 5.0]]))
    torch.testing.assert_close(k, torch.tensor([[0.0, 0.05, 0.2, 0.3, 0.3, 0.0]]))
    with pytest.raises(ShapeError):
        PathPreview(curvature=torch.zeros(2, 1), spacing=torch.ones(2), origin=torch.zeros(2),
                    errors=torch.zeros(2, 3))


@pytest.mark.parametrize("path", JET_PATHS)
def test_path_error_weighted_hessian_matches_autograd(path, monkeypatch):
    _path_jets_through(path, monkeypatch)
    g = torch.Generator().manual_seed(4)
    B, T, G = 2, 3, 12
    preview = PathPreview(curvature=0.02 + 0.03 * torch.rand(B, G, generator=g),
                          spacing=torch.tensor([2.0, 3.0]), origin=torch.tensor([0.0, 7.0]),
                          errors=torch.zeros(B, 3))
    dyn = PathErrorDynamics(BeliefDynamics(), preview)
    x, u = random_drift_states(B * T, g)
    xbar = torch.cat((x, torch.zeros(B * T, 3), torch.randn(B * T, 1, generator=g),
                      0.1 * torch.randn(B * T, 1, generator=g),
                      9 + 20 * torch.rand(B * T, 1, generator=g)), -1).reshape(B, T, 9)
    u = u.reshape(B, T, 2)
    w = torch.randn(B, T, 9, generator=g)
    H = dyn.weighted_hessian(xbar, u, w)
    A, Bm, H_too = dyn.linearize_with_hessian(xbar, u, w)     # the iLQR's one call
    for ours, alone in zip((A, Bm, H_too), (*dyn.linearize(xbar, u), H)):
        torch.testing.assert_close(ours, alone, rtol=0, atol=0)
    z = torch.cat((xbar, u), -1)
    for b in range(B):
        one = dyn.select(torch.tensor([b]))
        for i in range(T):
            def weighted(z, one=one, w=w[b, i]):
                return (w * one.step(z[None, None, :9], z[None, None, 9:])[0, 0]).sum()
            ref = torch.autograd.functional.hessian(weighted, z[b, i])
            torch.testing.assert_close(H[b, i], ref, rtol=1e-8, atol=1e-9)


def test_one_pass_path_linearization_equals_the_chained_one(monkeypatch):
    # Per-scenario frictions, rows with no DDP weight: the compiled pass over z against the
    # compiled path jets chained with the belief's (roundoff apart), its first-order jets'
    # Jacobians the second-order ones' to the bit; a learned residual keeps the chained
    # path.
    from torchdrift.dynamics import compiled
    from torchdrift.dynamics.belief import ConstantResidual
    from torchdrift.dynamics.nominal import NominalModel

    g = torch.Generator().manual_seed(5)
    B, T = 3, 6
    preview = PathPreview(curvature=0.02 + 0.03 * torch.rand(B, 12, generator=g),
                          spacing=torch.tensor([2.0, 3.0, 1.5]),
                          origin=torch.tensor([0.0, 7.0, 2.0]), errors=torch.zeros(B, 3))
    nominal = NominalModel(mu=torch.tensor([1.0, 0.8, 1.2]))
    dyn = PathErrorDynamics(BeliefDynamics(nominal), preview)
    x, u = random_drift_states(B * T, g)
    xbar = torch.cat((x, 0.01 * torch.rand(B * T, 3, generator=g),
                      torch.randn(B * T, 1, generator=g), 0.1 * torch.randn(B * T, 1, generator=g),
                      2 + 15 * torch.rand(B * T, 1, generator=g)), -1).reshape(B, T, 9)
    u = u.reshape(B, T, 2)
    w = torch.randn(B, T, 9, generator=g)
    w[1] = 0.0
    fast = compiled.path_linearization(dyn, xbar, u, w)
    assert fast is not None and (fast[2][1] == 0).all()
    first = compiled.path_linearization(dyn, xbar, u, None)      # first-order jets
    assert first[2] is None and torch.equal(first[0], fast[0]) and torch.equal(first[1], fast[1])
    with monkeypatch.context() as patch:
        patch.setattr(compiled, "path_linearization", lambda *args: None)
        chained = dyn.linearize_with_hessian(xbar, u, w)
    for ours, theirs in zip(fast, chained):
        torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=1e-12)
    offset = PathErrorDynamics(BeliefDynamics(nominal, ConstantResidual(torch.zeros(B, 3))),
                               preview)
    assert compiled.path_linearization(offset, xbar, u, w) is None
    assert compiled.path_linearization(dyn, xbar.float(), u.float(), None) is None


def test_braking_curvature_slows_the_reference_in_time_for_a_tight_arc():
    track = clothoid_track(20.0, 45.0, transition=40.0, tight_arc=4.0)
    a_y, V = torch.tensor([9.0]), torch.tensor([18.0])
    s_tight = track.tightest_point()
    for before in (5.0, 30.0, 60.0):       # metres before the tight arc's middle
        fr = project(track, track.at(torch.tensor([s_tight - before]))[0])
        k = float(braking_curvature(track, fr, V, a_y, 2.0, points=400)[0])
        # brute force: the slowest "brake from here to the drift speed there" over 0.5 m
        d = torch.arange(0.0, float(V[0]) ** 2 / 4.0, 0.05)
        k_d = track.at(fr.s + d)[2]
        v_cap2 = (a_y / k_d + 2 * 2.0 * d).min()
        assert k == pytest.approx(float(a_y / v_cap2), rel=2e-3)
        assert float(fr.k_p) - 1e-9 <= k <= 1 / 20.0
    # one deceleration per row: each row as alone
    fr = project(track, track.at(torch.tensor([s_tight - 30.0]))[0])
    two = project(track, track.at(torch.tensor([s_tight - 30.0] * 2))[0])
    per_row = braking_curvature(track, two, V.expand(2), a_y.expand(2), torch.tensor([0.5, 4.0]))
    for row, a in enumerate((0.5, 4.0)):
        alone = braking_curvature(track, fr, V, a_y, a)
        assert float(per_row[row]) == pytest.approx(float(alone[0]), rel=1e-12)
    assert float(per_row[0]) > float(per_row[1])
    # no need to brake at all: the foot point's own curvature
    fr = project(track, track.at(torch.tensor([s_tight - 30.0]))[0])
    k = braking_curvature(track, fr, V, a_y, 1e6)
    torch.testing.assert_close(k, fr.k_p, atol=1e-9, rtol=0)
    # the mirror image (a right-hand arc): no braking for it, or the same with both_ways
    mirror = track.mirror()
    fr = project(track, track.at(torch.tensor([s_tight - 30.0]))[0])
    fr_m = project(mirror, mirror.at(torch.tensor([s_tight - 30.0]))[0])
    left = braking_curvature(track, fr, V, a_y, 2.0)
    assert float(braking_curvature(mirror, fr_m, V, a_y, 2.0)) == 0.0
    torch.testing.assert_close(braking_curvature(mirror, fr_m, V, a_y, 2.0, both_ways=True),
                               left, rtol=1e-9, atol=0)


def test_curvature_bounds_cover_the_track_and_keep_the_configured_range_on_the_default():
    p = PathTrackingParams()
    assert curvature_bounds(clothoid_track(20.0, 45.0).k, p) == (1 / 50, 1 / 16)
    lower, upper = curvature_bounds(clothoid_track(30.0, 60.0, transition=40.0).k, p)
    assert lower == pytest.approx(0.9 / 60.0) and upper == 1 / 16
    assert curvature_bounds(torch.tensor([0.0, 1 / 12]), p) == pytest.approx((0.5 / 50, 1.25 / 12))
    k = reference_curvature(torch.tensor([[0.001, 0.03, 0.2]]), 0.0, torch.tensor([[0.01]]),
                            torch.tensor([[0.1]]))
    torch.testing.assert_close(k, torch.tensor([[0.01, 0.03, 0.1]]))
    # drift_both_ways: the magnitude limited, with the path's sign (left where k_p = 0)
    k_p = torch.tensor([[0.001, -0.001, -0.03, -0.2, 0.0]])
    k = reference_curvature(k_p, 0.0, torch.tensor([[0.01]]), torch.tensor([[0.1]]),
                            both_ways=True)
    torch.testing.assert_close(k, torch.tensor([[0.01, -0.01, -0.03, -0.1, 0.01]]))
    both = PathTrackingParams(drift_both_ways=True)
    assert curvature_bounds(torch.tensor([0.03, -1 / 12]), both) == pytest.approx(
        (1 / 50, 1.25 / 12))
    assert curvature_bounds(torch.tensor([0.03, -1 / 12]), p) == (0.5 / 50, 1 / 16)


def test_curvature_learning_drives_the_laps_error_slope_on_the_curvature_to_zero():
    # A synthetic loop whose lap error slope is p(theta) = 120 - 300 theta (m^2), 60 in the
    # first lap; row 1 never finishes a lap.
    learner = CurvatureGainLearner(2, gain=0.7, max_step=0.15, max_gain=0.6)
    d = torch.linspace(-0.015, 0.015, 50)

    def lap(number, first=False):
        p = 60.0 if first else 120.0 - 300.0 * float(learner.theta[0])
        for di in d:
            learner.record(torch.stack((di, di)), torch.stack((p * di, 5.0 * di)),
                           torch.tensor([True, True]))
        assert float(learner.error_slope[0]) == pytest.approx(p)
        learner.end_lap(torch.tensor([True, False]), torch.tensor([number, number]))
        return float(learner.theta[0])

    # lap 1 teaches nothing; lap 2 a probe with its slope's sign
    assert lap(1, first=True) == 0.0
    assert lap(2) == pytest.approx(PROBE) and not torch.isfinite(learner.slope[0])
    # lap 3: the secant of laps 2 and 3 is the line itself: 0.7 of the way to its root 0.4,
    # at most 0.15 a lap
    assert lap(3) == pytest.approx(0.1 + 0.15)
    assert float(learner.slope[0]) == pytest.approx(-300.0)
    assert lap(4) == pytest.approx(0.25 + 0.7 * 0.15)
    for number in range(5, 12):
        lap(number)
    assert float(learner.theta[0]) == pytest.approx(0.4, abs=1e-4)
    # row 1 kept its record (slope 5) and learned nothing; the feed-forward's formula
    assert float(learner.error_slope[1]) == pytest.approx(5.0) and learner.theta[1] == 0
    k_p, k_mean = torch.tensor([[0.05, 0.03], [0.05, 0.03]]), torch.tensor([0.04, 0.04])
    assert torch.allclose(learner.adapted(k_p, k_mean), torch.tensor(
        [[0.05 + 0.4 * 0.01, 0.03 - 0.4 * 0.01], [0.05, 0.03]]), atol=1e-6)
    # the bounds on a step and on theta
    bounded = CurvatureGainLearner(1, gain=1.0, max_step=0.25, max_gain=0.3)
    bounded.slope[0] = -1.0
    for expected in (0.25, 0.3):
        bounded.record(torch.tensor([0.01]), torch.tensor([10.0]), torch.tensor([True]))
        bounded.end_lap(torch.tensor([True]), torch.tensor([3]))
        assert float(bounded.theta[0]) == pytest.approx(expected)


def test_grip_turn_is_the_kinematic_turn_within_the_tires_grip():
    # path.recovery_slip's references: V the car's speed, at most sqrt(0.8 mu g / |k|);
    # beta = atan(b k), r = V k, delta = atan((a + b) k), no drive force; per row and stage.
    k = torch.tensor([[1 / 20.0, -1 / 40.0], [1 / 20.0, 1 / 20.0]], dtype=torch.float64)
    speed = torch.tensor([20.0, 8.0], dtype=torch.float64)
    mu = torch.tensor([1.0, 0.5], dtype=torch.float64)
    x, u = grip_turn(k, speed, mu, a=1.2, b=torch.tensor([1.1, 1.3], dtype=torch.float64))
    assert x.shape == (2, 2, 3) and u.shape == (2, 2, 2)
    cap = math.sqrt(0.8 * 9.81 * 20.0)                        # 12.5 m/s at R = 20 m, mu 1
    assert float(x[0, 0, 0]) == pytest.approx(cap)
    assert float(x[0, 1, 0]) == pytest.approx(math.sqrt(0.8 * 9.81 * 40.0))
    assert float(x[1, 0, 0]) == pytest.approx(8.0)            # below 0.8 * 0.5 g: its own
    torch.testing.assert_close(x[..., 2], x[..., 0] * k)
    assert float(x[1, 0, 1]) == pytest.approx(math.atan(1.3 / 20.0))
    assert float(x[0, 1, 1]) == pytest.approx(math.atan(-1.1 / 40.0))
    assert float(u[0, 0, 0]) == pytest.approx(math.atan(2.3 / 20.0))
    assert (u[..., 1] == 0).all()
    with pytest.raises(ParameterError, match="recovery_slip"):
        PathTrackingParams(recovery_slip=-5.0)
    with pytest.raises(ParameterError, match="grip_curvature"):
        PathTrackingParams(grip_curvature=-0.02)
    with pytest.raises(ParameterError, match="min_drift_fraction needs grip_curvature"):
        PathTrackingParams(min_drift_fraction=0.5)
    with pytest.raises(ParameterError, match="share of a lap's steps"):
        PathTrackingParams(min_drift_fraction=1.5, grip_curvature=0.02)
    with pytest.raises(ParameterError, match="grip_braking"):
        PathTrackingParams(grip_braking=0.0)
