"""The canonical in-memory scenario that every converter variant is normalised into.

Real ScenarioNet files differ by converter (float ``valid``, ``(T, 1)`` sizes, 2-D polylines, Python lists,
int vs str ids, swapped nuScenes ego size, ...). :func:`pcm_lite.data.scenarionet.canonicalize` maps all of
them onto
the dataclasses below, so that :mod:`pcm_lite.data.features` sees exactly one form.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Agent types the course distinguishes; every other MetaDrive object type maps to ``"OTHER"``.
AGENT_TYPES: tuple[str, ...] = ("VEHICLE", "PEDESTRIAN", "CYCLIST", "OTHER")


@dataclass
class Track:
    """One object's trajectory in the world frame, T steps at dt = 0.1 s.

    Values at steps where ``valid`` is False are meaningless (real files hold garbage there, not NaN).
    """

    id: str  #: track key, always a str
    type: str  #: one of :data:`AGENT_TYPES`
    position: np.ndarray  #: (T, 2) float64, metres
    heading: np.ndarray  #: (T,) float64, radians, counter-clockwise from +x
    velocity: np.ndarray  #: (T, 2) float64, m/s
    valid: np.ndarray  #: (T,) bool
    length: np.ndarray  #: (T,) float64, metres
    width: np.ndarray  #: (T,) float64, metres
    raw_type: str = ""  #: the type string as written in the file (``VEHICLE``, ``TRAFFIC_CONE``, ...)


@dataclass
class MapFeature:
    """One static map element as a 2-D point sequence (polygons are closed into a polyline)."""

    id: str  #: feature key, always a str
    type: str  #: the ScenarioNet type string, e.g. ``LANE_SURFACE_STREET``, ``ROAD_LINE_SOLID_SINGLE_WHITE``
    points: np.ndarray  #: (N, 2) float64, metres, world frame
    is_polygon: bool = False  #: True if the file stored a ``polygon`` (crosswalk, driveway, ...)
    entry_lanes: list[str] = field(default_factory=list)  #: lanes only: ids of predecessor lanes
    exit_lanes: list[str] = field(default_factory=list)  #: lanes only: ids of successor lanes
    #: lanes only: half the lane's width (m), the median over its points of the file's ``width`` (left and
    #: right half widths averaged); 0.0 when the file gives none (the off-road metric then takes a default)
    half_width: float = 0.0


@dataclass
class Scenario:
    """A whole scenario: tracks, static map, and the metadata the course uses."""

    id: str  #: scenario id
    dataset: str  #: ``metadata["dataset"]`` (``waymo``, ``nuscenes``, ``pcm-synthetic``, ...)
    length: int  #: T, the number of steps
    tracks: dict[str, Track]  #: track id -> track, file order kept
    map_features: dict[str, MapFeature]  #: feature id -> feature
    dt: float = 0.1  #: seconds per step
    current_time_index: int | None = None  #: the file's "now" step, if stored
    sdc_id: str | None = None  #: the self-driving car's track id, if stored
    tracks_to_predict: list[str] = field(default_factory=list)  #: track ids the file asks to predict
    city: str = ""  #: city / map name (synthetic: the preset; nuScenes: ``metadata["map"]``; else "")
    source: str = ""  #: the file it was read from
    metadata: dict = field(default_factory=dict)  #: the raw metadata dict, for anything else

    def __post_init__(self) -> None:
        """Check the one invariant everything relies on: every track has ``length`` rows."""
        for tid, tr in self.tracks.items():
            if tr.position.shape != (self.length, 2):
                raise ValueError(
                    f"{self.source or self.id}: tracks/{tid}/state/position has shape {tr.position.shape}, "
                    f"expected ({self.length}, 2)"
                )
