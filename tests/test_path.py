import math

import numpy as np
import pytest
import torch

from torchdrift.errors import ParameterError
from torchdrift.path import FrenetTracker, LookAheadPID, PathTrackingParams, Track, clothoid_track
from torchdrift.path.frenet import project
from torchdrift.path.tracking import curvature_ahead, look_ahead_error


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
