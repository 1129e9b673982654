"""Road layouts of the synthetic world: four-way and T junctions, straight and curved roads.

Each layout is drawn with a `roadmap.MapBuilder`: lanes, road lines and edges, sidewalks, crosswalks,
buildings and kerbside parking, and the routes through its movements (junction connectors, mid-block
crossing lanes, crosswalks), each entered only when its control allows: a traffic light's phase, a stop
sign, or nothing. A signalised layout gets a signal program: light states per movement over one cycle,
with WOMD's state codes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ofmpnet.data.scene import STEP_SECONDS, TYPE_CYCLIST, TYPE_VEHICLE
from ofmpnet.data.womd import ARROW_CAUTION, ARROW_GO, ARROW_STOP, CAUTION, GO, STOP
from ofmpnet.sim.roadmap import (
    EDGE_MEDIAN,
    LANE_BIKE,
    LANE_FREEWAY,
    LANE_SURFACE,
    LINE_BROKEN_WHITE,
    LINE_BROKEN_YELLOW,
    LINE_DOUBLE_YELLOW,
    LINE_PASSING_YELLOW,
    LINE_SOLID_WHITE,
    LINE_SOLID_YELLOW,
    MapBuilder,
    RoadMap,
    Route,
    bezier,
    left_normals,
    offset,
    rectangle,
    resample,
)

GO_STATES = (ARROW_GO, GO)
CAUTION_STATES = (ARROW_CAUTION, CAUTION)
# How a movement is controlled.
FREE, SIGNAL, STOP_SIGN = 0, 1, 2
LAYOUTS = ("four_way", "t_junction", "straight", "curved")

_SIDEWALK = 2.0  # sidewalk centre beyond the road edge
_PARKING = 2.4  # width of a parking strip


class _Cycle:
    """A signal program being written: phases of given durations, each a state per movement."""

    def __init__(self, builder: MapBuilder) -> None:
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


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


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


def _draw_arms(rng: np.random.Generator, layout: str, stop: bool) -> list[_Arm]:
    """A junction's arms, their directions a few degrees off square: lanes per direction drawn per road
    (all-way stops have one each way), kerbside parking on either side of roads under three lanes."""
    if layout == "four_way":
        lanes_a, lanes_b = (1 if stop else int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2])) for _ in range(2))
        spec = [(0.0, lanes_a), (90.0, lanes_b), (180.0, lanes_a), (270.0, lanes_b)]
    else:
        major = 1 if stop else int(rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))
        minor = 1 if stop else int(rng.choice([1, 2], p=[0.6, 0.4]))
        spec = [(0.0, major), (180.0, major), (270.0, minor)]
    width = float(rng.uniform(3.3, 3.8))
    return [
        _Arm(math.radians(angle) + float(rng.normal(0, math.radians(5))), lanes, width,
             rng.random() < 0.5 and lanes < 3, rng.random() < 0.5 and lanes < 3, float(rng.uniform(125, 140)))
        for angle, lanes in spec
    ]


def _set_clearances(arms: list[_Arm]) -> None:
    """Sets each arm's `r_edge`, where its road is clear of the other arms' roads, and its stop line."""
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


def _arm_lanes(builder: MapBuilder, arm: _Arm) -> None:
    """An arm's lanes both ways (their paths in `arm.inbound` and `arm.outbound`), the lines between
    them, and its kerbside parking."""
    rng = builder.rng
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


def _corners(builder: MapBuilder, arms: list[_Arm]) -> tuple[dict[int, int], dict[int, int]]:
    """Road edge and sidewalk from each arm's inbound side round to the next arm's outbound side (arms
    in angle order), with buildings along both; returns the walkway left and right of each arm."""
    rng = builder.rng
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
    return left_walkway, right_walkway


def _turn_lanes(arm: _Arm, other: _Arm, turn: str, targets: list[tuple[int, str]]) -> list[tuple[int, int]]:
    """The (inbound, outbound) lane pairs of a turn from `arm` into `other`: left from the innermost lane,
    right from the kerb lane, straight on from every lane but an innermost one left turns have to
    themselves (of three or more)."""
    if turn == "L":
        return [(0, 0)]
    if turn == "R":
        return [(arm.lanes - 1, other.lanes - 1)]
    first = 1 if arm.lanes >= 3 and any(t == "L" for _, t in targets) else 0
    return [(k, min(k, other.lanes - 1)) for k in range(first, arm.lanes)]


def _connectors(
    builder: MapBuilder, arms: list[_Arm], control: int, protected: bool
) -> dict[tuple[int, str], list[int]]:
    """Connector lanes through the junction, their movements (arrows for `protected` left turns) and the
    routes through them; returns the movements per (arm, turn)."""
    cycle_members: dict[tuple[int, str], list[int]] = {}
    for a, arm in enumerate(arms):
        targets = [(b, _turn(arm, other)) for b, other in enumerate(arms) if b != a]
        for b, turn in targets:
            other = arms[b]
            lanes = _turn_lanes(arm, other, turn, targets)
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
    return cycle_members


def _crosswalks_and_stop_signs(builder: MapBuilder, arms: list[_Arm], control: int, left_walkway: dict[int, int],
                               right_walkway: dict[int, int]) -> dict[int, int]:
    """Crosswalks across most arms (inside the stop line) and, at an all-way stop, a stop sign on each;
    returns the crosswalk movement per arm that has one."""
    walks: dict[int, int] = {}
    for a, arm in enumerate(arms):
        if builder.rng.random() < 0.8:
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
    return walks


def _junction_lights(rng: np.random.Generator, cycle: _Cycle, layout: str, protected: bool,
                     cycle_members: dict[tuple[int, str], list[int]], walks: dict[int, int]) -> None:
    """The signal program: each road in turn has green, left turns first on their own arrow where
    `protected` (else giving way to oncoming traffic), pedestrians crossing the other road beside it."""
    members = lambda arms_, turns: [m for a in arms_ for t in turns for m in cycle_members.get((a, t), [])]  # noqa: E731
    walk = lambda arms_: [walks[a] for a in arms_ if a in walks]  # noqa: E731
    # Arms 0 and 2 (of a T: 0 and 1) are one road, the others the crossing one.
    pairs = (((0, 2), (1, 3)), ((1, 3), (0, 2))) if layout == "four_way" else (((0, 1), (2,)), ((2,), (0, 1)))
    for pair, cross in pairs:
        if protected and len(pair) == 2:
            cycle.green(rng, members(pair, "L"), float(rng.uniform(5, 10)))
            cycle.green(rng, members(pair, "SR"), float(rng.uniform(18, 35)), walk(cross))
        else:
            cycle.green(rng, members(pair, "LSR"), float(rng.uniform(18, 35)), walk(cross))


def _junction(rng: np.random.Generator, layout: str, control: int) -> RoadMap:
    """A 4-way or T junction of straight arms, signalised (left turns protected or giving way, pedestrians
    walking beside the parallel traffic) or an all-way stop."""
    builder = MapBuilder(rng, float(rng.uniform(10.5, 15.5)))
    arms = _draw_arms(rng, layout, stop=control == STOP_SIGN)
    _set_clearances(arms)
    for arm in arms:
        _arm_lanes(builder, arm)
    left_walkway, right_walkway = _corners(builder, arms)
    protected = control == SIGNAL and rng.random() < 0.4
    cycle_members = _connectors(builder, arms, control, protected)
    walks = _crosswalks_and_stop_signs(builder, arms, control, left_walkway, right_walkway)
    cycle = _Cycle(builder)
    if control == SIGNAL:
        _junction_lights(rng, cycle, layout, protected, cycle_members, walks)
    return builder.finish(layout, cycle.table(), np.zeros(2))


# ---------------------------------------------------------------------------------------------- roads


@dataclasses.dataclass(frozen=True)
class _CrossSection:
    """Across a straight or curved road: lanes per direction and their width, a median, bike lanes or
    parking, and maybe a mid-block crossing (metres along the road from its middle) and its control."""

    freeway: bool
    lanes: int
    width: float
    median: float  # metres, 0 for none
    bike: bool
    parking: bool
    crossing: float | None
    control: int

    @classmethod
    def draw(cls, rng: np.random.Generator, freeway: bool) -> _CrossSection:
        """A random cross-section: freeways have more and wider lanes, a median, no crossing."""
        lanes = int(rng.choice([2, 3, 4]) if freeway else rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2]))
        width = float(rng.uniform(3.5, 3.8) if freeway else rng.uniform(3.2, 3.7))
        median = float(rng.uniform(2, 8)) if freeway or (lanes > 1 and rng.random() < 0.3) else 0.0
        bike = not freeway and rng.random() < 0.4
        parking = not freeway and not bike and rng.random() < 0.7
        crossing = None if freeway or rng.random() < 0.4 else float(rng.uniform(-25, 25))
        control = SIGNAL if crossing is not None and rng.random() < 0.6 else FREE
        return cls(freeway, lanes, width, median, bike, parking, crossing, control)

    @property
    def inner(self) -> float:
        """Offset of the innermost lane's inner side from the road's centre line."""
        return self.median / 2

    @property
    def outer(self) -> float:
        """Offset of the road edge from the centre line."""
        return self.inner + self.lanes * self.width + (1.6 if self.bike else 0.0) + (_PARKING if self.parking else 0.0)

    @property
    def lane_type(self) -> int:
        return LANE_FREEWAY if self.freeway else LANE_SURFACE


def _reference_line(rng: np.random.Generator, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """A road's centre line, straight or an arc, samples 0.25 m apart, and how far each sample lies
    along it from its middle."""
    half_length = float(rng.uniform(135, 150))
    if layout == "straight":
        ref = np.stack([np.linspace(-half_length, half_length, 1201), np.zeros(1201)], axis=1)
    else:
        radius, bend = float(rng.uniform(90, 300)), float(rng.choice([-1.0, 1.0]))
        theta = np.linspace(-half_length / radius, half_length / radius, 1201)
        ref = np.stack([radius * np.sin(theta), bend * radius * (1 - np.cos(theta))], axis=1)
    ref = resample(ref, 0.25)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref, axis=0), axis=1))]) - half_length
    return ref, along


def _road_lanes(builder: MapBuilder, ref: np.ndarray, along: np.ndarray, road: _CrossSection) -> list[int]:
    """The lanes both ways and their routes, each lane cut into approach, crossing lane and departure
    where the road has a crossing; returns the crossing lanes' movements."""
    if road.crossing is not None:
        cuts = (road.crossing - 6.0, road.crossing + 6.0)
        cut_index = [int(np.searchsorted(along, cut)) for cut in cuts]
    cycle_vehicles: list[int] = []

    def add_lane(lateral: float, direction: int, kinds: tuple[int, ...], lane_type: int) -> None:
        points = offset(ref, lateral)
        if direction < 0:
            points = points[::-1]
        if road.crossing is None:
            paths, movement = (builder.lane(points, lane_type, entry=True),), -1
        else:
            i0, i1 = cut_index if direction > 0 else (len(ref) - 1 - cut_index[1], len(ref) - 1 - cut_index[0])
            up = builder.lane(points[: i0 + 1], lane_type, entry=True)
            across = builder.lane(points[i0 : i1 + 1], lane_type, connector=True)
            paths = (up, across, builder.lane(points[i1:], lane_type))
            movement = builder.movement(across, road.control)
            cycle_vehicles.append(movement)
        for kind in kinds:
            builder.routes.append(Route(paths, kind, movement, slot=1 if movement >= 0 else -1))

    inner, lanes, width = road.inner, road.lanes, road.width
    for direction, side in ((1, -1.0), (-1, 1.0)):
        for k in range(lanes):
            shared = k == lanes - 1 and not (road.bike or road.freeway)  # cyclists ride in the kerb lane
            kinds = (TYPE_VEHICLE, TYPE_CYCLIST) if shared else (TYPE_VEHICLE,)
            add_lane(side * (inner + (k + 0.5) * width), direction, kinds, road.lane_type)
        if road.bike:
            add_lane(side * (inner + lanes * width + 0.8), direction, (TYPE_CYCLIST,), LANE_BIKE)
    return cycle_vehicles


def _road_centre(builder: MapBuilder, ref: np.ndarray, road: _CrossSection) -> None:
    """The median's edges, or the centre line between the two directions."""
    if road.median:
        for side in (-1.0, 1.0):
            builder.edge(offset(ref, side * road.inner), EDGE_MEDIAN)
    else:
        centre_type = (
            LINE_DOUBLE_YELLOW if road.lanes > 1
            else int(builder.rng.choice([LINE_BROKEN_YELLOW, LINE_PASSING_YELLOW, LINE_DOUBLE_YELLOW]))
        )
        builder.line(ref, centre_type)


def _road_side(builder: MapBuilder, ref: np.ndarray, road: _CrossSection, side: float) -> None:
    """One side of the road (`side` -1: right of the centre line, 1: left): lane lines, the road edge,
    the sidewalk beyond it (not along a freeway), kerbside parking and buildings."""
    rng, inner, lanes, width, outer = builder.rng, road.inner, road.lanes, road.width, road.outer
    for k in range(1, lanes):
        builder.line(offset(ref, side * (inner + k * width)), LINE_BROKEN_WHITE)
    if road.bike or road.parking:
        builder.line(offset(ref, side * (inner + lanes * width)), LINE_SOLID_WHITE)
    builder.edge(offset(ref, side * outer))
    if not road.freeway:
        walkway = resample(offset(ref, side * (outer + _SIDEWALK)))
        builder.walkways.append(walkway if side > 0 else walkway[::-1])
    if road.parking:
        kerb = offset(ref, side * (inner + lanes * width + 1.2))
        step = int(rng.integers(25, 31))  # samples 0.25 m apart: ~7 m
        for i in range(int(rng.integers(0, step)), len(kerb), step):
            tangent = kerb[min(i + 1, len(kerb) - 1)] - kerb[max(i - 1, 0)]
            heading = math.atan2(tangent[1], tangent[0]) + (0.0 if side < 0 else math.pi)
            builder.parking.append(np.array([[kerb[i, 0], kerb[i, 1], heading]]))
    if not road.freeway and rng.random() < 0.7:
        # Buildings along the road, as rectangles set back from the sidewalk (straight stretches).
        normals = left_normals(ref) * side
        for i in range(int(rng.integers(0, 40)), len(ref) - 1, int(rng.integers(60, 120))):
            if rng.random() < 0.75:
                tangent = ref[min(i + 1, len(ref) - 1)] - ref[i]
                tangent /= np.linalg.norm(tangent)
                depth = float(rng.uniform(8, 20))
                centre = ref[i] + normals[i] * (outer + _SIDEWALK + 3.0 + depth / 2)
                builder.buildings.append(rectangle(centre, tangent, float(rng.uniform(8, 24)), depth))


def _road(rng: np.random.Generator, layout: str) -> RoadMap:
    """A straight or curved road with lanes both ways (a freeway with a median, or a street with bike
    lanes and parking), and maybe a mid-block crosswalk, signalised or not."""
    freeway = rng.random() < 0.3
    builder = MapBuilder(rng, float(rng.uniform(24, 31) if freeway else rng.uniform(11, 17)))
    ref, along = _reference_line(rng, layout)
    road = _CrossSection.draw(rng, freeway)
    cycle_vehicles = _road_lanes(builder, ref, along, road)
    _road_centre(builder, ref, road)
    for side in (-1.0, 1.0):
        _road_side(builder, ref, road, side)
    if road.crossing is not None:
        k = int(np.argmin(np.abs(along - road.crossing)))
        normal, centre = left_normals(ref)[k], ref[k]
        outer = road.outer
        polygon = rectangle(centre, normal, 2 * outer + 0.6, 3.5)
        builder.crosswalk(polygon, centre - normal * outer, centre + normal * outer, road.control, 0, 1)
    cycle = _Cycle(builder)
    if road.control == SIGNAL:
        walks = [crossing_.movement for crossing_ in builder.crossings]
        cycle.green(rng, cycle_vehicles, float(rng.uniform(20, 40)))
        cycle.phase(float(rng.uniform(5, 8)), {m: GO for m in walks})
        cycle.phase(max(cycle.crossing[m] for m in walks), {})  # until the last walker is across
    centre = ref[int(np.argmin(np.abs(along - (road.crossing if road.crossing is not None else 0.0))))]
    return builder.finish(layout, cycle.table(), centre)


def build_map(rng: np.random.Generator, layout: str) -> RoadMap:
    """A random map of the named layout (one of `LAYOUTS`)."""
    if layout in ("four_way", "t_junction"):
        return _junction(rng, layout, SIGNAL if rng.random() < 0.7 else STOP_SIGN)
    if layout in ("straight", "curved"):
        return _road(rng, layout)
    raise ValueError(f"unknown layout {layout!r}; choose from {', '.join(LAYOUTS)}")

