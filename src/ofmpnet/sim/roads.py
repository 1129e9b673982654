"""Road layouts of the synthetic world: map features as WOMD has them, and the paths agents follow.

A layout is drawn in a local frame (junction or road centre at the origin, metres, right-hand traffic)
and then moved by a random rigid transform, as WOMD maps sit anywhere in a city's frame. It gives

- `features`: lane centres (types 1-3), road lines, road edges, crosswalks and stop signs, polylines
  sampled every 0.5 m (what the motion tf.Example's roadgraph and the Scenario's map features hold);
- `paths`: what agents drive or walk along, each a polyline 0.5 m apart: every lane, including the
  connector lanes through junctions, plus the sidewalks and crosswalks of pedestrians;
- `routes`: sequences of paths from a map entry to a map exit, through at most one `Movement`: a
  connector, a mid-block crossing lane or a crosswalk, entered only when its control allows (traffic
  light phase, stop sign, or nothing), and never while a conflicting movement is in use;
- a signal program per junction: light states per movement over one cycle, with WOMD's state codes.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np

from ofmpnet.data.scene import STEP_SECONDS, TYPE_CYCLIST, TYPE_VEHICLE
from ofmpnet.data.womd import ARROW_CAUTION, ARROW_GO, ARROW_STOP, CAUTION, GO, STOP

SPACING = 0.5  # metres between polyline samples, as in WOMD

# Sub-types of map.proto.
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3
LINE_BROKEN_WHITE, LINE_SOLID_WHITE = 1, 2
LINE_BROKEN_YELLOW, LINE_SOLID_YELLOW, LINE_DOUBLE_YELLOW, LINE_PASSING_YELLOW = 4, 6, 7, 8
EDGE_BOUNDARY, EDGE_MEDIAN = 1, 2
GO_STATES = (ARROW_GO, GO)
CAUTION_STATES = (ARROW_CAUTION, CAUTION)
# How a movement is controlled.
FREE, SIGNAL, STOP_SIGN = 0, 1, 2
LAYOUTS = ("four_way", "t_junction", "straight", "curved")

ALIAS_METRES = 6.0  # metres at each end of a connector where agents queue with those of its neighbour lane
_CONFLICT_VEHICLES = 3.0  # metres between movement paths below which two movements conflict
_CONFLICT_CROSSWALK = 2.6
_SIDEWALK = 2.0  # sidewalk centre beyond the road edge
_PARKING = 2.4  # width of a parking strip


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
    control: int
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


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _rectangle(centre: np.ndarray, along: np.ndarray, length: float, width: float) -> np.ndarray:
    """[4, 2] corners of a rectangle centred at `centre` with its length along unit `along`."""
    across = np.array([-along[1], along[0]])
    half_l, half_w = along * length / 2, across * width / 2
    return np.stack(
        [centre - half_l - half_w, centre + half_l - half_w, centre + half_l + half_w, centre - half_l + half_w]
    )


# ---------------------------------------------------------------------------------------------- builder


class _Builder:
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
                self.buildings.append(_rectangle(centre, along, size, depth))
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


class _Cycle:
    """A signal program being written: phases of given durations, each a state per movement."""

    def __init__(self, builder: _Builder) -> None:
        self.movements = builder.movements
        # Seconds a slow pedestrian (1 m/s) needs for each crosswalk.
        self.crossing = {i: builder.paths[m.path].length for i, m in enumerate(self.movements) if m.pedestrian}
        self.rows: list[np.ndarray] = []

    def red(self) -> np.ndarray:
        return np.array([ARROW_STOP if m.arrow else STOP for m in self.movements], dtype=np.int8)

    def phase(self, seconds: float, states: dict[int, int]) -> None:
        row = self.red()
        for movement, state in states.items():
            row[movement] = state
        self.rows += [row] * max(1, round(seconds / STEP_SECONDS))

    def green(self, rng: np.random.Generator, movements: list[int], seconds: float, walks: list[int] = ()) -> None:
        """Green for vehicle `movements` (arrows where the light has them), then caution and all-red.
        Pedestrians may start across `walks` early enough in the green to be over by its end."""
        go = {m: ARROW_GO if self.movements[m].arrow else GO for m in movements}
        caution = {m: ARROW_CAUTION if self.movements[m].arrow else CAUTION for m in movements}
        caution_seconds, red_seconds = float(rng.uniform(3.0, 4.0)), float(rng.uniform(1.0, 2.0))
        walk_seconds = 0.0
        if walks:
            clearance = max(self.crossing[m] for m in walks) - caution_seconds - red_seconds
            walk_seconds = min(max(seconds - clearance, 4.0), seconds)
            self.phase(walk_seconds, go | {m: GO for m in walks})
        if seconds > walk_seconds:
            self.phase(seconds - walk_seconds, go)
        self.phase(caution_seconds, caution)
        self.phase(red_seconds, {})

    def table(self) -> np.ndarray:
        if not self.rows:
            return self.red()[None]
        return np.stack(self.rows)


# ---------------------------------------------------------------------------------------------- junctions


@dataclasses.dataclass
class _Arm:
    """One road leaving a junction: axis `u` outward, `n` its left; inbound lanes on +n, outbound on -n."""

    angle: float
    lanes: int  # per direction
    width: float
    park_in: bool
    park_out: bool
    length: float
    r_edge: float = 0.0  # where the road edges turn into the corner
    r_stop: float = 0.0  # where inbound lanes end and outbound lanes start
    inbound: list[int] = dataclasses.field(default_factory=list)
    outbound: list[int] = dataclasses.field(default_factory=list)
    crosswalk: bool = False

    @property
    def u(self) -> np.ndarray:
        return _unit(self.angle)

    @property
    def n(self) -> np.ndarray:
        return _unit(self.angle + math.pi / 2)

    @property
    def half_in(self) -> float:
        return self.lanes * self.width + (_PARKING if self.park_in else 0.0)

    @property
    def half_out(self) -> float:
        return self.lanes * self.width + (_PARKING if self.park_out else 0.0)

    def point(self, r: float, lateral: float) -> np.ndarray:
        return r * self.u + lateral * self.n

    def ray(self, r0: float, r1: float, lateral: float) -> np.ndarray:
        return np.stack([self.point(r0, lateral), self.point(r1, lateral)])


def _turn(arm_from: _Arm, arm_to: _Arm) -> str:
    heading_in = arm_from.angle + math.pi
    turn = (arm_to.angle - heading_in + math.pi) % (2 * math.pi) - math.pi
    if abs(turn) < math.radians(45):
        return "S"
    return "L" if turn > 0 else "R"


def _junction(rng: np.random.Generator, layout: str, control: int) -> RoadMap:
    """A 4-way or T junction of straight arms, signalised (left turns protected or giving way, pedestrians
    walking beside the parallel traffic) or an all-way stop."""
    speed = float(rng.uniform(10.5, 15.5))
    builder = _Builder(rng, speed)
    jitter = lambda: float(rng.normal(0, math.radians(5)))  # noqa: E731
    stop = control == STOP_SIGN  # all-way stops are for one lane each way
    if layout == "four_way":
        lanes_a, lanes_b = (1 if stop else int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2])) for _ in range(2))
        spec = [(0.0, lanes_a), (90.0, lanes_b), (180.0, lanes_a), (270.0, lanes_b)]
    else:
        major = 1 if stop else int(rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))
        minor = 1 if stop else int(rng.choice([1, 2], p=[0.6, 0.4]))
        spec = [(0.0, major), (180.0, major), (270.0, minor)]
    width = float(rng.uniform(3.3, 3.8))
    arms = [
        _Arm(math.radians(angle) + jitter(), lanes, width, rng.random() < 0.5 and lanes < 3,
             rng.random() < 0.5 and lanes < 3, float(rng.uniform(125, 140)))
        for angle, lanes in spec
    ]
    # Where the arms' roads clear each other.
    for arm in arms:
        r_edge = 6.0
        for other in arms:
            if other is arm:
                continue
            phi = abs((other.angle - arm.angle + math.pi) % (2 * math.pi) - math.pi)
            if phi < math.radians(135):
                half = max(other.half_in, other.half_out)
                r_edge = max(r_edge, (half + 3.0 + max(arm.half_in, arm.half_out) * abs(math.cos(phi))) / math.sin(phi))
        arm.r_edge = r_edge
        arm.r_stop = r_edge + 5.5
    # Lanes and the lines between them.
    for arm in arms:
        for k in range(arm.lanes):
            lateral = (k + 0.5) * arm.width
            arm.inbound.append(builder.lane(arm.ray(arm.length, arm.r_stop, lateral), entry=True))
            arm.outbound.append(builder.lane(arm.ray(arm.r_stop, arm.length, -lateral)))
        centre_type = int(rng.choice([LINE_DOUBLE_YELLOW, LINE_SOLID_YELLOW, LINE_BROKEN_YELLOW], p=[0.7, 0.15, 0.15]))
        builder.line(arm.ray(arm.r_stop, arm.length, 0.0), centre_type)
        solid = min(arm.r_stop + 30.0, arm.length)
        for k in range(1, arm.lanes):
            builder.line(arm.ray(arm.r_stop, solid, k * arm.width), LINE_SOLID_WHITE)
            builder.line(arm.ray(solid, arm.length, k * arm.width), LINE_BROKEN_WHITE)
            builder.line(arm.ray(arm.r_stop, arm.length, -k * arm.width), LINE_BROKEN_WHITE)
        for side, parked in ((1.0, arm.park_in), (-1.0, arm.park_out)):
            if parked:
                builder.line(arm.ray(arm.r_stop, arm.length, side * arm.lanes * arm.width), LINE_SOLID_WHITE)
                start = arm.point(arm.r_stop + 6.0, side * (arm.lanes * arm.width + 1.2))
                heading = arm.angle + (math.pi if side > 0 else 0.0)
                builder.park_along(start, arm.u, arm.length - arm.r_stop - 6.0, heading)
    # Corners: road edge and sidewalk from one arm's inbound side round to the next arm's outbound side.
    order = sorted(range(len(arms)), key=lambda i: arms[i].angle % (2 * math.pi))
    left_walkway, right_walkway = {}, {}
    for position, index in enumerate(order):
        arm, nxt = arms[index], arms[order[(position + 1) % len(order)]]
        corner = bezier(arm.point(arm.r_edge, arm.half_in), -arm.u, nxt.point(nxt.r_edge, -nxt.half_out), nxt.u, 0.45)
        edge = np.concatenate([arm.ray(arm.length, arm.r_edge, arm.half_in), corner[1:-1],
                               nxt.ray(nxt.r_edge, nxt.length, -nxt.half_out)])
        builder.edge(edge)
        walkway = resample(offset(resample(edge, 1.0), -_SIDEWALK))
        builder.walkways.append(walkway)
        left_walkway[index] = right_walkway[order[(position + 1) % len(order)]] = len(builder.walkways) - 1
        for side_arm, lateral in ((arm, arm.half_in), (nxt, -nxt.half_out)):
            if rng.random() < 0.7:
                outward = side_arm.n * math.copysign(1.0, lateral)
                start = side_arm.point(side_arm.r_edge + 3.0, lateral) + outward * (_SIDEWALK + 1.5)
                builder.buildings_along(start, side_arm.u, outward, side_arm.length - side_arm.r_edge - 3.0)
    # Connectors and their movements; signals give left turns their own phase or let them give way.
    protected = control == SIGNAL and rng.random() < 0.4
    cycle_members: dict[tuple[int, str], list[int]] = {}
    for a, arm in enumerate(arms):
        targets = [(b, _turn(arm, other)) for b, other in enumerate(arms) if b != a]
        for b, turn in targets:
            other = arms[b]
            if turn == "L":
                lanes = [(0, 0)]
            elif turn == "R":
                lanes = [(arm.lanes - 1, other.lanes - 1)]
            else:
                first = 1 if arm.lanes >= 3 and any(t == "L" for _, t in targets) else 0
                lanes = [(k, min(k, other.lanes - 1)) for k in range(first, arm.lanes)]
            for k, j in lanes:
                start, end = builder.paths[arm.inbound[k]], builder.paths[other.outbound[j]]
                bend = 0.33 if turn == "S" else 0.45
                curve = bezier(start.points[-1], -arm.u, end.points[0], other.u, bend)
                connector = builder.lane(curve, connector=True)
                movement = builder.movement(connector, control, arrow=protected and turn == "L")
                cycle_members.setdefault((a, turn), []).append(movement)
                weight = {"S": 0.5, "L": 0.25, "R": 0.25}[turn] / len(lanes)
                paths = (arm.inbound[k], connector, other.outbound[j])
                builder.routes.append(Route(paths, TYPE_VEHICLE, movement, turn, weight, slot=1))
                if k == arm.lanes - 1 and j == other.lanes - 1 and turn != "L":
                    builder.routes.append(Route(paths, TYPE_CYCLIST, movement, turn, weight, slot=1))
    # Crosswalks (inside the stop line) and stop signs.
    walks: dict[int, int] = {}
    for a, arm in enumerate(arms):
        if rng.random() < 0.8:
            r = arm.r_edge + 2.75
            polygon = np.stack([arm.point(arm.r_edge + 1.0, -arm.half_out - 0.3),
                                arm.point(arm.r_edge + 4.5, -arm.half_out - 0.3),
                                arm.point(arm.r_edge + 4.5, arm.half_in + 0.3),
                                arm.point(arm.r_edge + 1.0, arm.half_in + 0.3)])
            builder.crosswalk(polygon, arm.point(r, -arm.half_out), arm.point(r, arm.half_in),
                              SIGNAL if control == SIGNAL else FREE, right_walkway[a], left_walkway[a])
            walks[a] = builder.crossings[-1].movement
        if control == STOP_SIGN:
            lane_ids = tuple(builder.paths[p].lane_id for p in arm.inbound)
            builder.feature("stop_sign", arm.point(arm.r_stop + 1.0, arm.half_in + 0.8)[None], lanes=lane_ids)
    cycle = _Cycle(builder)
    if control == SIGNAL:
        members = lambda arms_, turns: [m for a in arms_ for t in turns for m in cycle_members.get((a, t), [])]  # noqa: E731
        walk = lambda arms_: [walks[a] for a in arms_ if a in walks]  # noqa: E731
        # Arms 0 and 2 (of a T: 0 and 1) are one road, the others the crossing one.
        pairs = (((0, 2), (1, 3)), ((1, 3), (0, 2))) if layout == "four_way" else (((0, 1), (2,)), ((2,), (0, 1)))
        for pair, cross in pairs:
            if protected and len(pair) == 2:
                cycle.green(rng, members(pair, "L"), float(rng.uniform(5, 10)))
                cycle.green(rng, members(pair, "SR"), float(rng.uniform(18, 35)), walk(cross))
            else:  # left turns give way to oncoming traffic
                cycle.green(rng, members(pair, "LSR"), float(rng.uniform(18, 35)), walk(cross))
    return builder.finish(layout, cycle.table(), np.zeros(2))


# ---------------------------------------------------------------------------------------------- roads


def _road(rng: np.random.Generator, layout: str) -> RoadMap:
    """A straight or curved road with lanes both ways (a freeway with a median, or a street with bike
    lanes and parking), and maybe a mid-block crosswalk, signalised or not."""
    freeway = rng.random() < 0.3
    speed = float(rng.uniform(24, 31) if freeway else rng.uniform(11, 17))
    builder = _Builder(rng, speed)
    half_length = float(rng.uniform(135, 150))
    if layout == "straight":
        ref = np.stack([np.linspace(-half_length, half_length, 1201), np.zeros(1201)], axis=1)
    else:
        radius, bend = float(rng.uniform(90, 300)), float(rng.choice([-1.0, 1.0]))
        theta = np.linspace(-half_length / radius, half_length / radius, 1201)
        ref = np.stack([radius * np.sin(theta), bend * radius * (1 - np.cos(theta))], axis=1)
    ref = resample(ref, 0.25)
    lanes = int(rng.choice([2, 3, 4]) if freeway else rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2]))
    width = float(rng.uniform(3.5, 3.8) if freeway else rng.uniform(3.2, 3.7))
    median = float(rng.uniform(2, 8)) if freeway or (lanes > 1 and rng.random() < 0.3) else 0.0
    bike = not freeway and rng.random() < 0.4
    parking = not freeway and not bike and rng.random() < 0.7
    lane_type = LANE_FREEWAY if freeway else LANE_SURFACE
    crossing = None if freeway or rng.random() < 0.4 else float(rng.uniform(-25, 25))
    control = SIGNAL if crossing is not None and rng.random() < 0.6 else FREE
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))]) - half_length
    if crossing is not None:
        # Each lane is cut into approach, crossing lane and departure at these distances along the road.
        cuts = (crossing - 6.0, crossing + 6.0)
        cut_index = [int(np.searchsorted(along, cut)) for cut in cuts]

    cycle_vehicles: list[int] = []

    def add_lane(lateral: float, direction: int, kinds: tuple[int, ...], lane_type: int) -> None:
        points = offset(ref, lateral)
        if direction < 0:
            points = points[::-1]
        if crossing is None:
            paths, movement = (builder.lane(points, lane_type, entry=True),), -1
        else:
            i0, i1 = cut_index if direction > 0 else (len(ref) - 1 - cut_index[1], len(ref) - 1 - cut_index[0])
            up = builder.lane(points[: i0 + 1], lane_type, entry=True)
            across = builder.lane(points[i0 : i1 + 1], lane_type, connector=True)
            paths = (up, across, builder.lane(points[i1:], lane_type))
            movement = builder.movement(across, control)
            cycle_vehicles.append(movement)
        for kind in kinds:
            builder.routes.append(Route(paths, kind, movement, slot=1 if movement >= 0 else -1))

    inner = median / 2
    for direction, side in ((1, -1.0), (-1, 1.0)):
        for k in range(lanes):
            kinds = (TYPE_VEHICLE, TYPE_CYCLIST) if k == lanes - 1 and not (bike or freeway) else (TYPE_VEHICLE,)
            add_lane(side * (inner + (k + 0.5) * width), direction, kinds, lane_type)
        if bike:
            add_lane(side * (inner + lanes * width + 0.8), direction, (TYPE_CYCLIST,), LANE_BIKE)
    # Lines, edges, parking.
    outer = inner + lanes * width + (1.6 if bike else 0.0) + (_PARKING if parking else 0.0)
    if median:
        for side in (-1.0, 1.0):
            builder.edge(offset(ref, side * inner), EDGE_MEDIAN)
    else:
        centre_type = (
            LINE_DOUBLE_YELLOW if lanes > 1
            else int(rng.choice([LINE_BROKEN_YELLOW, LINE_PASSING_YELLOW, LINE_DOUBLE_YELLOW]))
        )
        builder.line(ref, centre_type)
    for side in (-1.0, 1.0):
        for k in range(1, lanes):
            builder.line(offset(ref, side * (inner + k * width)), LINE_BROKEN_WHITE)
        if bike or parking:
            builder.line(offset(ref, side * (inner + lanes * width)), LINE_SOLID_WHITE)
        builder.edge(offset(ref, side * outer))
        if not freeway:  # no one walks along a freeway
            walkway = resample(offset(ref, side * (outer + _SIDEWALK)))
            builder.walkways.append(walkway if side > 0 else walkway[::-1])
        if parking:
            kerb = offset(ref, side * (inner + lanes * width + 1.2))
            step = int(rng.integers(25, 31))  # samples 0.25 m apart: ~7 m
            for i in range(int(rng.integers(0, step)), len(kerb), step):
                tangent = kerb[min(i + 1, len(kerb) - 1)] - kerb[max(i - 1, 0)]
                heading = math.atan2(tangent[1], tangent[0]) + (0.0 if side < 0 else math.pi)
                builder.parking.append(np.array([[kerb[i, 0], kerb[i, 1], heading]]))
        if not freeway and rng.random() < 0.7:
            # Buildings along the road, as rectangles set back from the sidewalk (straight stretches).
            normals = left_normals(ref) * side
            for i in range(int(rng.integers(0, 40)), len(ref) - 1, int(rng.integers(60, 120))):
                if rng.random() < 0.75:
                    tangent = ref[min(i + 1, len(ref) - 1)] - ref[i]
                    tangent /= np.linalg.norm(tangent)
                    depth = float(rng.uniform(8, 20))
                    centre = ref[i] + normals[i] * (outer + _SIDEWALK + 3.0 + depth / 2)
                    builder.buildings.append(_rectangle(centre, tangent, float(rng.uniform(8, 24)), depth))
    if crossing is not None:
        k = int(np.argmin(np.abs(along - crossing)))
        normal, centre = left_normals(ref)[k], ref[k]
        polygon = _rectangle(centre, normal, 2 * outer + 0.6, 3.5)
        builder.crosswalk(polygon, centre - normal * outer, centre + normal * outer, control, 0, 1)
    cycle = _Cycle(builder)
    if control == SIGNAL:
        walks = [crossing_.movement for crossing_ in builder.crossings]
        cycle.green(rng, cycle_vehicles, float(rng.uniform(20, 40)))
        cycle.phase(float(rng.uniform(5, 8)), {m: GO for m in walks})
        cycle.phase(max(cycle.crossing[m] for m in walks), {})  # until the last walker is across
    centre = ref[int(np.argmin(np.abs(along - (crossing if crossing is not None else 0.0))))]
    return builder.finish(layout, cycle.table(), centre)


def build_map(rng: np.random.Generator, layout: str) -> RoadMap:
    """A random map of the named layout (one of `LAYOUTS`)."""
    if layout in ("four_way", "t_junction"):
        return _junction(rng, layout, SIGNAL if rng.random() < 0.7 else STOP_SIGN)
    if layout in ("straight", "curved"):
        return _road(rng, layout)
    raise ValueError(f"unknown layout {layout!r}; choose from {', '.join(LAYOUTS)}")

