"""Reference paths and look-ahead-error path tracking (paper Sec. IV-A)."""

from torchdrift.path.frenet import FrenetState, FrenetTracker, project
from torchdrift.path.track import Track, clothoid_track
from torchdrift.path.tracking import LookAheadPID, PathTrackingParams

__all__ = [
    "FrenetState",
    "FrenetTracker",
    "LookAheadPID",
    "PathTrackingParams",
    "Track",
    "clothoid_track",
    "project",
]
