"""What a synthetic road map is, and the builder that draws one: WOMD map features and the paths agents follow.

A layout (`ofmpnet.sim.roads`) is drawn with a `MapBuilder` in a local frame (junction or road centre at
the origin, metres, right-hand traffic) and then moved by a random rigid transform, as WOMD maps sit
anywhere in a city's frame. The `RoadMap` it gives holds

- `features`: lane centres (types 1-3), road lines, road edges, crosswalks and stop signs, polylines
  sampled every 0.5 m (what the motion tf.Example's roadgraph and the Scenario's map features hold);
- `paths`: what agents drive or walk along, each a polyline 0.5 m apart: every lane, including the
  connector lanes through junctions, plus the sidewalks and crosswalks of pedestrians;
- `routes`: sequences of paths from a map entry to a map exit, through at most one `Movement`: a
  connector, a mid-block crossing lane or a crosswalk, entered only when its control allows, and never
  while a conflicting movement is in use;
- the pairs of conflicting movements, and the layout's signal program.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

SPACING = 0.5  # metres between polyline samples, as in WOMD

# Sub-types of map.proto.
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3
LINE_BROKEN_WHITE, LINE_SOLID_WHITE = 1, 2
LINE_BROKEN_YELLOW, LINE_SOLID_YELLOW, LINE_DOUBLE_YELLOW, LINE_PASSING_YELLOW = 4, 6, 7, 8
EDGE_BOUNDARY, EDGE_MEDIAN = 1, 2

ALIAS_METRES = 6.0  # metres at each end of a connector where agents queue with those of its neighbour lane
_CONFLICT_VEHICLES = 3.0  # metres between movement paths below which two movements conflict
_CONFLICT_CROSSWALK = 2.6


@dataclasses.dataclass
class Feature:
    """One map.proto feature: a polyline (lane, road_line, road_edge), a polygon (crosswalk) or a point
    (stop_sign), in metres, float64 [n, 2]."""

    id: int
    kind: str
    points: np.ndarray
    subtype: int = 0
    lanes: tuple[int, ...] = ()  # stop sign: the lanes it controls
    entry_lanes: list[int] = dataclasses.field(default_factory=list)
    exit_lanes: list[int] = dataclasses.field(default_factory=list)
    speed_limit: float = 0.0  # lanes, m/s


@dataclasses.dataclass
class Path:
    """A polyline agents move along, samples about `SPACING` apart."""

    points: np.ndarray  # float64 [n, 2]
    lane_id: int = -1  # the lane feature it is, -1 for pedestrian paths
    lane_type: int = 0  # that lane's type
    connector: bool = False  # a junction or crossing lane: queues alias with its neighbours at both ends
    entry: bool = False  # vehicles arrive at its start
    length: float = dataclasses.field(init=False)  # metres; kept by the map's rigid move

    def __post_init__(self) -> None:
        delta = np.diff(self.points, axis=0)
        self.length = float(np.hypot(delta[:, 0], delta[:, 1]).sum())


@dataclasses.dataclass(frozen=True)
class Route:
    """Paths from an entry to an exit. At most one movement; `turn` is L, S or R through a junction."""

    paths: tuple[int, ...]
    kind: int  # the agent type it is for
    movement: int = -1
    turn: str = "S"
    weight: float = 1.0
    slot: int = -1  # position of the movement's path in `paths`


@dataclasses.dataclass(frozen=True)
class Movement:
    """A controlled path: entered only when `control` allows and no conflicting movement is in use."""

    path: int
    control: int  # roads.FREE, SIGNAL or STOP_SIGN
    arrow: bool = False  # its light shows arrow states
    pedestrian: bool = False


@dataclasses.dataclass(frozen=True)
class Crossing:
    """A crosswalk's pedestrian path with the sidewalk points (walkway, index) at its two ends."""

    path: int
    movement: int
    ends: tuple[tuple[int, int], tuple[int, int]]


@dataclasses.dataclass
class RoadMap:
    """One layout: map features, agent paths and routes, movements, their conflicts and lights."""

    layout: str
    features: list[Feature]
    paths: list[Path]
    routes: list[Route]
    movements: list[Movement]
    conflicts: np.ndarray  # int64 [P, 2], both orders
    conflict_zones: np.ndarray  # [P, 2]: where along the second movement's path it meets the first
    signal_cycle: np.ndarray  # int8 [cycle steps, movements] state codes (for SIGNAL movements)
    signal_offset: int  # steps into the cycle at simulation step 0
    walkways: list[np.ndarray]  # sidewalk polylines
    crossings: list[Crossing]
    buildings: list[np.ndarray]  # [4, 2] footprints, occluders only
    parking: np.ndarray  # [K, 3] x, y, heading of kerbside parking spots
    centre: np.ndarray  # [2], where the action is (the junction)
    z: float  # ground elevation
    speed_limit: float  # m/s

    def light_states(self, num_steps: int) -> np.ndarray:
        """int8 [num_steps, movements] state codes from simulation step 0 on."""
        steps = (np.arange(num_steps) + self.signal_offset) % len(self.signal_cycle)
        return self.signal_cycle[steps]

    def add_path(self, points: np.ndarray) -> int:
        self.paths.append(Path(points))
        return len(self.paths) - 1

    def add_route(self, route: Route) -> int:
        self.routes.append(route)
        return len(self.routes) - 1


# ---------------------------------------------------------------------------------------------- geometry


def resample(points: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """A polyline resampled every `spacing` metres of arc length, keeping its end point."""
    delta = np.diff(points, axis=0)
    steps = np.hypot(delta[:, 0], delta[:, 1])
    total = float(steps.sum())
    at = np.arange(0.0, total, spacing)
    if total - at[-1] < 0.1 * spacing:
        at[-1] = total
    else:
        at = np.append(at, total)
    if len(points) == 2:
        return points[0] + (at / total)[:, None] * delta[0]
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    return np.stack([np.interp(at, dist, points[:, 0]), np.interp(at, dist, points[:, 1])], axis=1)


def bezier(p0: np.ndarray, h0: np.ndarray, p3: np.ndarray, h3: np.ndarray, bend: float = 0.39) -> np.ndarray:
    """Dense cubic Bezier from p0 heading h0 to p3 heading h3 (unit vectors); `bend` scales the control arms."""
    arm = bend * np.linalg.norm(p3 - p0)
    p1, p2 = p0 + h0 * arm, p3 - h3 * arm
    t = np.linspace(0.0, 1.0, 81)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def left_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals to the left of a polyline's direction, per point."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def offset(points: np.ndarray, lateral: float) -> np.ndarray:
    """The polyline shifted `lateral` metres to its left (negative: right)."""
    return points + lateral * left_normals(points)


def rectangle(centre: np.ndarray, along: np.ndarray, length: float, width: float) -> np.ndarray:
    """[4, 2] corners of a rectangle centred at `centre` with its length along unit `along`."""
    across = np.array([-along[1], along[0]])
    half_l, half_w = along * length / 2, across * width / 2
    return np.stack(
        [centre - half_l - half_w, centre + half_l - half_w, centre + half_l + half_w, centre - half_l + half_w]
    )


# ---------------------------------------------------------------------------------------------- builder


class MapBuilder:
    """Accumulates features, paths, routes and movements while a layout is drawn."""

    def __init__(self, rng: np.random.Generator, speed_limit: float) -> None:
        self.rng = rng
        self.speed_limit = speed_limit
        self.features: list[Feature] = []
        self.paths: list[Path] = []
        self.routes: list[Route] = []
        self.movements: list[Movement] = []
        self.walkways: list[np.ndarray] = []
        self.crossings: list[Crossing] = []
        self.buildings: list[np.ndarray] = []
        self.parking: list[np.ndarray] = []  # [k, 3] x, y, heading
        self.next_id = int(rng.integers(1, 400))

    def feature(self, kind: str, points: np.ndarray, subtype: int = 0, **extra) -> Feature:
        feature = Feature(self.next_id, kind, points, subtype, **extra)
        self.next_id += 1 + int(self.rng.integers(0, 3))  # WOMD's ids have gaps
        self.features.append(feature)
        return feature

    def lane(self, points: np.ndarray, lane_type: int = LANE_SURFACE, connector: bool = False,
             entry: bool = False) -> int:
        """Adds a lane feature and its path; returns the path index."""
        points = resample(points)
        lane = self.feature("lane", points, lane_type, speed_limit=self.speed_limit)
        self.paths.append(Path(points, lane.id, lane_type, connector, entry))
        return len(self.paths) - 1

    def line(self, points: np.ndarray, line_type: int) -> None:
        self.feature("road_line", resample(points), line_type)

    def edge(self, points: np.ndarray, edge_type: int = EDGE_BOUNDARY) -> None:
        self.feature("road_edge", resample(points), edge_type)

    def movement(self, path: int, control: int, arrow: bool = False, pedestrian: bool = False) -> int:
        self.movements.append(Movement(path, control, arrow, pedestrian))
        return len(self.movements) - 1

    def crosswalk(self, polygon: np.ndarray, side_a: np.ndarray, side_b: np.ndarray, control: int,
                  walkway_a: int, walkway_b: int) -> None:
        """A crosswalk polygon, and a pedestrian path across it from kerb point side_a to side_b that
        joins walkways `walkway_a` and `walkway_b` at their nearest points."""
        self.feature("crosswalk", polygon)
        path = len(self.paths)
        self.paths.append(Path(resample(np.stack([side_a, side_b]))))
        movement = self.movement(path, control, pedestrian=True)
        ends = tuple(
            (walkway, int(np.argmin(np.linalg.norm(self.walkways[walkway] - side, axis=1))))
            for walkway, side in ((walkway_a, side_a), (walkway_b, side_b))
        )
        self.crossings.append(Crossing(path, movement, ends))

    def buildings_along(self, start: np.ndarray, along: np.ndarray, outward: np.ndarray, length: float) -> None:
        """A row of building footprints beside a straight stretch of road, `start` at the row's kerb side."""
        at = float(self.rng.uniform(0, 6))
        while at < length - 6:
            size = float(self.rng.uniform(8, 30))
            depth = float(self.rng.uniform(8, 20))
            size = min(size, length - at)
            if self.rng.random() < 0.8:
                centre = start + along * (at + size / 2) + outward * (depth / 2 + float(self.rng.uniform(1, 5)))
                self.buildings.append(rectangle(centre, along, size, depth))
            at += size + float(self.rng.uniform(2, 14))

    def park_along(self, start: np.ndarray, along: np.ndarray, length: float, heading: float) -> None:
        """Kerbside parking spots every ~7 m on a straight strip from `start`."""
        at = np.arange(float(self.rng.uniform(2, 6)), length - 3, float(self.rng.uniform(6.2, 7.5)))[:, None]
        self.parking.append(np.concatenate([start + along * at, np.full((len(at), 1), heading)], axis=1))

    def conflicts(self) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (a, b) of movements whose paths come close, apart from where two connectors queue
        together (near their shared start or end lane); and for each, the stretch [from, to] of b's path
        (metres) near a's: all of it unless b is a crosswalk."""
        if not self.movements:
            return np.zeros((0, 2), dtype=np.int64), np.zeros((0, 2))
        predecessor, successor = {}, {}
        for route in self.routes:
            for a, b in zip(route.paths, route.paths[1:]):
                successor[a], predecessor[b] = b, a
        points, along, starts = [], [], []
        for movement in self.movements:
            path = self.paths[movement.path].points
            keep = np.unique(np.append(np.arange(0, len(path), 4), len(path) - 1))
            starts.append(sum(len(p) for p in points))
            points.append(path[keep])
            along.append(keep * SPACING)
        flat = np.concatenate(points)
        dx, dy = flat[:, None, 0] - flat[None, :, 0], flat[:, None, 1] - flat[None, :, 1]
        squared = dx * dx + dy * dy
        count = len(self.movements)
        pedestrian = np.array([m.pedestrian for m in self.movements])
        for i, j in itertools.permutations(range(count), 2):
            mi, mj = self.movements[i], self.movements[j]
            if mi.pedestrian or mj.pedestrian:
                continue
            shared_start = predecessor.get(mi.path, -1) == predecessor.get(mj.path, -2)
            shared_end = successor.get(mi.path, -1) == successor.get(mj.path, -2)
            if shared_start or shared_end:
                # Ignore points where the two queue together: near their common start or end lane.
                ai, aj = along[i], along[j]
                outside_i = ((ai > ALIAS_METRES) | ~shared_start) & ((ai < ai[-1] - ALIAS_METRES) | ~shared_end)
                block = squared[starts[i] : starts[i] + len(ai), starts[j] : starts[j] + len(aj)]
                block[~outside_i, :] = np.inf
                outside_j = ((aj > ALIAS_METRES) | ~shared_start) & ((aj < aj[-1] - ALIAS_METRES) | ~shared_end)
                block[:, ~outside_j] = np.inf
        closest = np.minimum.reduceat(np.minimum.reduceat(squared, starts, axis=0), starts, axis=1)
        limit = np.where(pedestrian[:, None] | pedestrian[None, :], _CONFLICT_CROSSWALK, _CONFLICT_VEHICLES)
        conflict = (closest < limit**2) & ~np.eye(count, dtype=bool) & ~(pedestrian[:, None] & pedestrian[None, :])
        pairs = np.argwhere(conflict).astype(np.int64)
        zones = np.tile([-np.inf, np.inf], (len(pairs), 1))
        for row, (i, j) in enumerate(pairs):
            if pedestrian[j]:
                block = squared[starts[i] : starts[i] + len(along[i]), starts[j] : starts[j] + len(along[j])]
                near = along[j][block.min(0) < limit[i, j] ** 2]
                zones[row] = near.min() - 2 * SPACING * 4, near.max() + 2 * SPACING * 4
        return pairs, zones

    def link_lanes(self) -> None:
        """Fills the lane features' entry and exit lanes from the vehicle routes."""
        by_id = {feature.id: feature for feature in self.features if feature.kind == "lane"}
        for route in self.routes:
            for a, b in zip(route.paths, route.paths[1:]):
                first, second = by_id[self.paths[a].lane_id], by_id[self.paths[b].lane_id]
                if second.id not in first.exit_lanes:
                    first.exit_lanes.append(second.id)
                    second.entry_lanes.append(first.id)

    def finish(self, layout: str, cycle: np.ndarray, centre: np.ndarray) -> RoadMap:
        """The map, moved by a random rotation and translation."""
        self.link_lanes()
        conflicts, zones = self.conflicts()
        angle = float(self.rng.uniform(-math.pi, math.pi))
        rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        shift = self.rng.uniform(-6000, 6000, size=2)

        parking = np.concatenate(self.parking) if self.parking else np.zeros((0, 3))
        pieces = [f.points for f in self.features] + [p.points for p in self.paths] + self.walkways + self.buildings
        pieces += [parking[:, :2], centre[None]]
        moved = np.split(np.concatenate(pieces) @ rotation.T + shift, np.cumsum([len(p) for p in pieces])[:-1])
        for feature, points in zip(self.features, moved):
            feature.points = points
        for path, points in zip(self.paths, moved[len(self.features) :]):
            path.points = points
        rest = moved[len(self.features) + len(self.paths) :]
        walkways, rest = rest[: len(self.walkways)], rest[len(self.walkways) :]
        buildings, rest = rest[: len(self.buildings)], rest[len(self.buildings) :]
        parking = np.concatenate([rest[0], parking[:, 2:] + angle], axis=1)
        return RoadMap(
            layout=layout,
            features=self.features,
            paths=self.paths,
            routes=self.routes,
            movements=self.movements,
            conflicts=conflicts,
            conflict_zones=zones,
            signal_cycle=cycle,
            signal_offset=int(self.rng.integers(0, len(cycle))),
            walkways=walkways,
            crossings=self.crossings,
            buildings=buildings,
            parking=parking,
            centre=rest[1][0],
            z=float(self.rng.uniform(-60, 250)),
            speed_limit=self.speed_limit,
        )
