"""Per-frame state values from a world snapshot: the one function that the feature extractor
(all frames of a dataset at once) and the simulator (every step) both call.

CONTRACT (shared by features, simulator and models; implemented in issue 4):

``World`` holds N vehicles in any number of independent snapshots; vehicles see neighbours
only within the same ``group`` (e.g. one group per recording × frame in feature extraction,
one per ego world in the simulator). ``compute_state(world, schema)`` returns a
``StateFrame`` whose ``values[i]`` are the schema's columns for vehicle i (the per-frame
values i_t; callers stack 4 frames into a window), plus the gap (m, bumper to bumper) and
closing speed (m/s, positive = approaching) per direction of ``DIRECTIONS`` (NaN = no
neighbour). TTC = gap / closing speed where closing speed > 0, TTC_CAP where a neighbour
exists but does not close in, 0 on overlap, TTC_ABSENT (-1) where there is none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlirl.features.schema import FeatureSchema


@dataclass
class World:
    group: np.ndarray  # int64 [N], snapshot id; neighbours only within a group
    track_id: np.ndarray  # int64 [N]
    x: np.ndarray  # float64 [N], m, centre, along travel
    y: np.ndarray  # float64 [N], m, centre, to the left
    vx: np.ndarray  # float64 [N], m/s
    vy: np.ndarray  # float64 [N], m/s
    ax_prev: np.ndarray  # float64 [N], m/s², action of the previous decision step
    ay_prev: np.ndarray  # float64 [N], m/s²
    length: np.ndarray  # float64 [N], m
    width: np.ndarray  # float64 [N], m
    lane_id: np.ndarray  # int64 [N], 1 = leftmost, 0 = off the lanes
    lane_centre_y: np.ndarray  # float64 [N], m, centre of the vehicle's lane (its y if lane 0)
    road_left_y: np.ndarray  # float64 [N], m, left road edge (first lane boundary)
    road_right_y: np.ndarray  # float64 [N], m, right road edge (last lane boundary)
    neighbour_ids: np.ndarray | None = None  # int64 [N, 8] track ids per direction, 0 = none


@dataclass
class StateFrame:
    values: np.ndarray  # float32 [N, F], schema.columns order
    gaps: np.ndarray  # float32 [N, 8], m, NaN = none
    closing_speeds: np.ndarray  # float32 [N, 8], m/s, NaN = none


def compute_state(world: World, schema: FeatureSchema) -> StateFrame:
    """State values of every vehicle of ``world``. Vectorised: no Python loop over vehicles."""
    raise NotImplementedError("issue 4")
