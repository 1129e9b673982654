"""Predictions that need no training, in the form a model's take: the floor every learned model must beat.

`constant_velocity_prediction` moves every agent valid at the current step on at its current velocity
and heading, and renders that future into the waypoint grids exactly as the ground truth is rendered
(`ofmpnet.grids.build_grids`): its occupancy is the predicted observed occupancy (probability 0 or 1),
its backward flow the predicted flow. Agents not seen at all in the history cannot be extrapolated, so
the occluded prediction is zero. The result plugs into `ofmpnet.metrics.compute_metrics` as `pred`.

`follow_lanes` is the same extrapolation on the map: a moving vehicle on a lane centre drives along that lane at
its current speed, into the straightest lane that goes on from it, rather than straight ahead.
`speed_spread_occupancy` is the mean occupancy of either extrapolation at the current speeds scaled by a few
factors: where each vehicle may be if it speeds up or slows down. Both are beyond the paper and the authors'
code (neither extrapolates): our reconstruction, measured in docs/demo.md ("Baselines").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import torch

from ofmpnet.data import womd
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, STEP_SECONDS, TYPE_VEHICLE, Scene
from ofmpnet.grids import build_grids, waypoint_key
from ofmpnet.task import TaskConfig

_KEYS = (waypoint_key("observed_occupancy"), waypoint_key("flow"))


def extrapolate(scene: Scene, speed_factor: float = 1.0) -> Scene:
    """The scene with its future replaced: agents valid now keep their current velocity (times `speed_factor`),
    heading and size; all other agents have no future state. The history is unchanged."""
    now = scene.valid[:, CURRENT_STEP]
    future = slice(CURRENT_STEP + 1, NUM_STEPS)
    seconds = (np.arange(CURRENT_STEP + 1, NUM_STEPS) - CURRENT_STEP) * STEP_SECONDS
    fields = {}
    for name in ("x", "y", "bbox_yaw", "length", "width", "velocity_x", "velocity_y"):
        values = getattr(scene, name).copy()
        current = values[:, CURRENT_STEP : CURRENT_STEP + 1].astype(np.float64)
        if name in ("x", "y"):
            velocity = getattr(scene, f"velocity_{name}")[:, CURRENT_STEP : CURRENT_STEP + 1].astype(np.float64)
            current = current + velocity * (speed_factor * seconds)
        values[:, future] = np.where(now[:, None], current, -1)
        fields[name] = values
    valid = scene.valid.copy()
    valid[:, future] = now[:, None]
    return dataclasses.replace(scene, **fields, valid=valid)


def constant_velocity_prediction(
    scenes: Scene | Sequence[Scene], config: TaskConfig | None = None, device: torch.device | str | None = None,
    lanes: bool = False,
) -> dict[str, torch.Tensor]:
    """Predicted vehicle grids of the constant-velocity extrapolation (`follow_lanes` with `lanes`, else
    `extrapolate`): observed_occupancy and occluded_occupancy [B, K, H, W, 1] and flow [B, K, H, W, 2], float32."""
    config = config or TaskConfig()
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    future = follow_lanes if lanes else extrapolate
    grids = build_grids([future(scene) for scene in scenes], config, keys=_KEYS, device=device)
    observed = grids[waypoint_key("observed_occupancy")].to(torch.float32)
    return {
        "observed_occupancy": observed,
        "occluded_occupancy": torch.zeros_like(observed),
        "flow": grids[waypoint_key("flow")].clone(),
    }


def speed_spread_occupancy(
    scenes: Scene | Sequence[Scene], factors: Sequence[float], config: TaskConfig | None = None,
    device: torch.device | str | None = None, lanes: bool = False, unscaled: torch.Tensor | None = None,
) -> torch.Tensor:
    """[B, K, H, W, 1] float32: the mean over `factors` of the vehicle occupancy that `constant_velocity_prediction`
    renders when every agent moves at its current velocity times the factor (which vehicles follow a lane is
    decided at their unscaled speed). `unscaled`, that prediction's occupancy where the caller has it already,
    stands for factor 1 rather than being rendered again."""
    config = config or TaskConfig()
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    if not factors or not all(math.isfinite(factor) and factor >= 0 for factor in factors):
        raise ValueError(f"speed factors must be one or more finite numbers of 0 or more, not {list(factors)}")
    future = follow_lanes if lanes else extrapolate
    key = waypoint_key("observed_occupancy")
    total = None
    for factor in factors:
        if factor == 1.0 and unscaled is not None:
            occupancy = unscaled
        else:
            moved = [future(scene, factor) for scene in scenes]
            occupancy = build_grids(moved, config, keys=(key,), device=device)[key].to(torch.float32)
        total = occupancy if total is None else total + occupancy
    return total / len(factors)


# --- Lane following --------------------------------------------------------------------------------------------

LANE_TYPES = tuple(womd.POLYLINE_TYPE_OFFSETS["lane"] + sub for sub in (1, 2))  # freeway, surface street (no bike lane)
MATCH_DISTANCE_M = 2.0  # the farthest a vehicle's centre may lie from the lane centre it follows
MATCH_ANGLE_RAD = math.pi / 4  # the most its heading of travel may differ from the lane's
ANGLE_COST_M = 2.0  # in choosing among near lanes, one radian of heading difference weighs as these metres
SUCCESSOR_GAP_M = 1.0  # a lane goes on into every lane whose first sample lies this near its last
SUCCESSOR_HEADING_M = 5.0  # a successor's heading is taken over its first metres
MIN_FOLLOW_SPEED_M_S = 0.5  # slower vehicles (standing, creeping) are extrapolated straight
OFFSET_DECAY_S = 3.0  # a vehicle's offset from the lane centre, and from its heading, fade linearly over this time


@dataclasses.dataclass
class _Lanes:
    """A scene's lane centres as polylines (float64 metres, consecutive points distinct), the lanes each goes on
    into, and all their segments at once for matching: first point, extent and polyline (ascending)."""

    points: list[np.ndarray]
    successors: list[list[int]]
    start: np.ndarray
    vector: np.ndarray
    lane: np.ndarray

    @classmethod
    def of(cls, scene: Scene) -> _Lanes | None:
        """The lane centres of `scene` (samples of `LANE_TYPES`, split where the id changes), or None if it has
        none."""
        keep = scene.roadgraph_valid & np.isin(scene.roadgraph_type, LANE_TYPES)
        xy = scene.roadgraph_xyz[keep, :2].astype(np.float64)
        ident = scene.roadgraph_id[keep]
        points = []
        for line in np.split(xy, np.flatnonzero(ident[1:] != ident[:-1]) + 1):
            line = line[np.concatenate([[True], np.any(line[1:] != line[:-1], axis=1)])] if len(line) else line
            if len(line) >= 2:
                points.append(line)
        if not points:
            return None
        gaps = np.stack([line[-1] for line in points])[:, None] - np.stack([line[0] for line in points])[None]
        follows = np.hypot(gaps[..., 0], gaps[..., 1]) <= SUCCESSOR_GAP_M
        np.fill_diagonal(follows, False)
        vectors = [np.diff(line, axis=0) for line in points]
        return cls(
            points=points,
            successors=[np.flatnonzero(row).tolist() for row in follows],
            start=np.concatenate([line[:-1] for line in points]),
            vector=np.concatenate(vectors),
            lane=np.concatenate([np.full(len(v), i) for i, v in enumerate(vectors)]),
        )

    def match(self, position: np.ndarray, heading: np.ndarray) -> tuple[np.ndarray, ...]:
        """For vehicles at `position` [A, 2] travelling at `heading` [A] (radians): the segment each follows (-1:
        none within MATCH_DISTANCE_M and MATCH_ANGLE_RAD), how far along its line the vehicle lies (in
        segment lengths: below 0 before its start, above 1 past its end), its signed offset to the left of the
        lane centre (m) and its heading less the lane's (radians). Distances are to the segments, ends included."""
        relative = position[:, None] - self.start[None]  # [A, S, 2]
        length2 = np.einsum("sc,sc->s", self.vector, self.vector)
        projection = np.einsum("asc,sc->as", relative, self.vector) / length2
        off = relative - np.clip(projection, 0.0, 1.0)[..., None] * self.vector
        distance = np.hypot(off[..., 0], off[..., 1])
        turn = _wrap(heading[:, None] - np.arctan2(self.vector[:, 1], self.vector[:, 0])[None])
        cost = np.where((distance <= MATCH_DISTANCE_M) & (np.abs(turn) <= MATCH_ANGLE_RAD),
                        distance + ANGLE_COST_M * np.abs(turn), np.inf)
        segment = cost.argmin(axis=1)
        rows = np.arange(len(position))
        segment = np.where(np.isfinite(cost[rows, segment]), segment, -1)
        vector = self.vector[segment]
        offset = (vector[:, 0] * off[rows, segment, 1] - vector[:, 1] * off[rows, segment, 0]) / np.sqrt(
            length2[segment])
        return segment, projection[rows, segment], offset, turn[rows, segment]

    def route(self, segment: int, along: float, distance: float) -> np.ndarray:
        """The polyline [n >= 2, 2] a vehicle drives from its projection on the line of `segment` (`along` of it,
        `match`'s) for at least `distance` metres where the lanes go on that far: along its lane, then at each
        lane's end into the successor whose heading turns least from that end's, never into a lane twice. Past
        its lane's end (`along` >= 1 on the last segment), it goes on along that segment."""
        lane = int(self.lane[segment])
        line = self.points[lane]
        first = segment - int(np.searchsorted(self.lane, lane)) + 1  # the polyline's point after the segment's start
        past_end = along >= 1 and first == len(line) - 1
        start = self.start[segment] + along * self.vector[segment]
        if past_end:
            return np.stack([start, start + self.vector[segment]])
        parts = [start[None], line[first:] if along < 1 else line[first + 1:]]
        ahead = _length(np.concatenate(parts))
        seen = {lane}
        while ahead < distance:
            options = [j for j in self.successors[lane] if j not in seen]
            if not options:
                break
            end = _heading(line[-1] - line[-2])
            lane = min(options, key=lambda j: abs(_wrap(self._entry_heading(j) - end)))
            line = self.points[lane]
            parts.append(line[1:])
            ahead += _length(line)
            seen.add(lane)
        path = np.concatenate(parts)
        return path[np.concatenate([[True], np.any(path[1:] != path[:-1], axis=1)])]  # no step of length 0

    def _entry_heading(self, lane: int) -> float:
        line = self.points[lane]
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
        far = min(int(np.searchsorted(arc, SUCCESSOR_HEADING_M)), len(line) - 1)
        return _heading(line[far] - line[0])


def follow_lanes(scene: Scene, speed_factor: float = 1.0) -> Scene:
    """`extrapolate`, but each vehicle valid now, moving at MIN_FOLLOW_SPEED_M_S or more and within
    MATCH_DISTANCE_M and MATCH_ANGLE_RAD of a lane centre, drives `_Lanes.route` at its current speed (times
    `speed_factor`), its box turned with the lane; its offset from the centre and its box's from the lane's
    heading (modulo half a turn: a box turned by pi is the same box) fade out over OFFSET_DECAY_S. Beyond where
    the lanes go, it goes on straight along the last segment. All other agents are `extrapolate`'s."""
    result = extrapolate(scene, speed_factor)
    lanes = _Lanes.of(scene)
    now = CURRENT_STEP
    speed = np.hypot(scene.velocity_x[:, now], scene.velocity_y[:, now]).astype(np.float64)
    movers = np.flatnonzero(scene.valid[:, now] & (scene.agent_type == TYPE_VEHICLE) & (speed >= MIN_FOLLOW_SPEED_M_S))
    if lanes is None or not len(movers):
        return result
    position = np.stack([scene.x[movers, now], scene.y[movers, now]], axis=1).astype(np.float64)
    heading = np.arctan2(scene.velocity_y[movers, now], scene.velocity_x[movers, now]).astype(np.float64)
    segment, along, offset, turn = lanes.match(position, heading)
    yaw_offset = _wrap_half(scene.bbox_yaw[movers, now].astype(np.float64) - heading + turn)
    seconds = (np.arange(now + 1, NUM_STEPS) - now) * STEP_SECONDS
    fade = np.clip(1.0 - seconds / OFFSET_DECAY_S, 0.0, None)
    x, y, yaw = result.x.copy(), result.y.copy(), result.bbox_yaw.copy()
    for i in np.flatnonzero(segment >= 0):
        agent = movers[i]
        distances = speed[agent] * speed_factor * seconds
        centre, tangent = _along(lanes.route(segment[i], along[i], distances[-1]), distances)
        shift = offset[i] * fade
        x[agent, now + 1:] = centre[:, 0] - np.sin(tangent) * shift
        y[agent, now + 1:] = centre[:, 1] + np.cos(tangent) * shift
        yaw[agent, now + 1:] = tangent + yaw_offset[i] * fade
    return dataclasses.replace(result, x=x, y=y, bbox_yaw=yaw)


def _along(path: np.ndarray, distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points [T, 2] at `distances` [T] (increasing, metres) along `path`, straight on past its end, and the
    heading of the segment each lies on [T]."""
    steps = np.diff(path, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(steps[:, 0], steps[:, 1]))])
    segment = np.clip(np.searchsorted(arc, distances, side="right") - 1, 0, len(steps) - 1)
    into = (distances - arc[segment]) / np.maximum(arc[segment + 1] - arc[segment], 1e-12)
    return path[segment] + into[:, None] * steps[segment], np.arctan2(steps[segment, 1], steps[segment, 0])


def _length(line: np.ndarray) -> float:
    return float(np.hypot(*np.diff(line, axis=0).T).sum())


def _heading(vector: np.ndarray) -> float:
    return math.atan2(vector[1], vector[0])


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    """Angles into [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def _wrap_half(angle: np.ndarray) -> np.ndarray:
    """Angles into [-pi / 2, pi / 2): the turn that brings a box (symmetric under a half turn) to a heading."""
    return (angle + np.pi / 2) % np.pi - np.pi / 2
