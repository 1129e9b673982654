"""Who takes part in a scene: vehicles, cyclists and pedestrians with WOMD-like sizes and driving styles,
where they start, where they go, and when the later ones arrive.

Each agent has a route (`roadmap.Route`) and Intelligent Driver Model parameters (desired speed, time
headway, acceleration, comfortable deceleration, standstill gap). Agents present at the start of the
warm-up are spread along the lanes (queued at red lights and stop signs); the others arrive at the map
entries as Poisson processes and enter once there is room. Pedestrians walk sidewalk routes, most of
them across a crosswalk; they arrive from doorways along the sidewalks.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ofmpnet.data.scene import STEP_SECONDS, TYPE_CYCLIST, TYPE_PEDESTRIAN, TYPE_VEHICLE
from ofmpnet.sim import roads
from ofmpnet.sim.roadmap import LANE_BIKE, SPACING, RoadMap, Route, resample

# Vehicle classes: share, (length, width, height) ranges in metres, desired-speed factor, acceleration.
_VEHICLE_CLASSES = (
    (0.78, ((4.2, 4.9), (1.75, 2.0), (1.4, 1.65)), 1.0, (1.4, 2.4)),  # cars
    (0.14, ((4.8, 5.9), (1.95, 2.2), (1.7, 2.1)), 0.97, (1.2, 2.0)),  # SUVs, vans, pick-ups
    (0.05, ((7.5, 12.5), (2.4, 2.6), (2.8, 3.6)), 0.85, (0.7, 1.2)),  # trucks, buses
    (0.03, ((3.4, 4.0), (1.55, 1.7), (1.4, 1.55)), 1.0, (1.5, 2.5)),  # small cars
)
_CLASS_SHARES = np.cumsum([c[0] for c in _VEHICLE_CLASSES])[:-1]


@dataclasses.dataclass(frozen=True)
class Traffic:
    """How busy a scene is: vehicle arrivals per entry lane and second, the share of cyclists among
    arrivals on lanes they may use, pedestrians arriving per second, parked-car occupancy."""

    vehicle_rate: tuple[float, float] = (0.07, 0.3)
    cyclist_share: float = 0.06
    pedestrian_rate: tuple[float, float] = (0.15, 0.7)
    parked_share: tuple[float, float] = (0.4, 0.9)


@dataclasses.dataclass
class Population:
    """Every agent of one scene's simulation, initial ones first, then arrivals grouped by entry queue
    in arrival order. Arrays are [N]; lengths in metres, speeds m/s, accelerations m/s^2."""

    route: np.ndarray  # int64, index into RoadMap.routes
    kind: np.ndarray  # int64, TYPE_*
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    desired_speed: np.ndarray
    headway: np.ndarray  # s
    acceleration: np.ndarray
    deceleration: np.ndarray
    min_gap: np.ndarray
    lateral: np.ndarray  # offset from the path, metres to its left
    start: np.ndarray  # position along the route when it appears (centre)
    start_speed: np.ndarray
    arrival: np.ndarray  # int64, simulation step it may appear at (0 for initial agents)
    queue: np.ndarray  # int64, entry queue (arrivals enter one after another), -1 for initial agents

    @property
    def size(self) -> int:
        return len(self.route)


class _Agents:
    """Rows of a Population being drawn."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, route: int, kind: int, shape: tuple[float, float, float], idm: tuple[float, ...], lateral: float,
            start: float, speed: float, arrival: int, queue: int) -> None:
        self.rows.append((route, kind, *shape, *idm, lateral, start, speed, arrival, queue))

    def population(self) -> Population:
        names = [field.name for field in dataclasses.fields(Population)]
        columns = list(zip(*self.rows)) if self.rows else [()] * len(names)
        integer = {"route", "kind", "arrival", "queue"}
        return Population(**{
            name: np.array(column, dtype=np.int64 if name in integer else np.float64)
            for name, column in zip(names, columns)
        })


def _vehicle(rng: np.random.Generator, speed_limit: float) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """A vehicle's (length, width, height) and IDM (v0, T, a, b, s0)."""
    u = rng.random(9)
    share, sizes, speed_factor, accel = _VEHICLE_CLASSES[int(np.searchsorted(_CLASS_SHARES, u[0]))]
    shape = tuple(low + (high - low) * float(x) for (low, high), x in zip(sizes, u[1:4]))
    idm = (
        speed_limit * speed_factor * (0.88 + 0.27 * float(u[4])),
        1.0 + 0.8 * float(u[5]),
        accel[0] + (accel[1] - accel[0]) * float(u[6]),
        1.8 + 1.2 * float(u[7]),
        1.6 + 1.0 * float(u[8]),
    )
    return shape, idm


def _cyclist(rng: np.random.Generator) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    u = rng.random(5)
    shape = (1.6 + 0.4 * float(u[0]), 0.6 + 0.3 * float(u[1]), 1.6 + 0.3 * float(u[2]))
    return shape, (3.5 + 3.5 * float(u[3]), 1.0, 0.8 + 0.5 * float(u[4]), 1.5, 1.2)


def _pedestrian(rng: np.random.Generator) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    u = rng.random(4)
    side = 0.45 + 0.5 * float(u[0])
    shape = (side * (0.8 + 0.3 * float(u[1])), side, 1.5 + 0.45 * float(u[2]))
    return shape, (1.0 + 0.7 * float(u[3]), 0.6, 0.8, 1.5, 0.4)


def _draw(
    rng: np.random.Generator, kind: int, speed_limit: float
) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    if kind == TYPE_VEHICLE:
        return _vehicle(rng, speed_limit)
    if kind == TYPE_CYCLIST:
        return _cyclist(rng)
    return _pedestrian(rng)


def _lateral(rng: np.random.Generator, kind: int, route: Route, road_map: RoadMap) -> float:
    """Offset from the path: cyclists keep to the kerb in a car lane, others wander a little."""
    if kind == TYPE_CYCLIST and road_map.paths[route.paths[0]].lane_type != LANE_BIKE:
        return -float(rng.uniform(0.95, 1.25))
    if kind == TYPE_PEDESTRIAN:
        return float(rng.uniform(-0.9, 0.9))
    return float(rng.normal(0, 0.08))


def _route_starts(road_map: RoadMap, route: Route) -> np.ndarray:
    lengths = [road_map.paths[p].length for p in route.paths]
    return np.concatenate([[0.0], np.cumsum(lengths)])


def _choose(rng: np.random.Generator, routes: list[int], road_map: RoadMap) -> int:
    weights = np.array([road_map.routes[r].weight for r in routes])
    return routes[int(rng.choice(len(routes), p=weights / weights.sum()))]


def pedestrian_route(rng: np.random.Generator, road_map: RoadMap) -> int:
    """Draws a pedestrian route, adds it (and its sidewalk paths) to the map, returns its index: along a
    sidewalk to a crosswalk, across, and on along the far sidewalk; or just along a sidewalk."""
    steps = lambda metres: max(2, int(metres / SPACING))  # noqa: E731
    if road_map.crossings and rng.random() < 0.75:
        crossing = road_map.crossings[int(rng.integers(len(road_map.crossings)))]
        forward = rng.random() < 0.5
        (walk_in, index_in), (walk_out, index_out) = crossing.ends if forward else crossing.ends[::-1]
        across = road_map.paths[crossing.path].points
        if not forward:
            across = across[::-1]
        sidewalk_in, sidewalk_out = road_map.walkways[walk_in], road_map.walkways[walk_out]
        n_in, n_out = steps(rng.uniform(6, 45)), steps(rng.uniform(8, 50))
        if rng.random() < 0.5:
            approach = sidewalk_in[max(0, index_in - n_in) : index_in + 1]
        else:
            approach = sidewalk_in[index_in : index_in + n_in + 1][::-1]
        if rng.random() < 0.5:
            leave = sidewalk_out[index_out : index_out + n_out + 1]
        else:
            leave = sidewalk_out[max(0, index_out - n_out) : index_out + 1][::-1]
        first = road_map.add_path(resample(np.concatenate([approach, across[:1]])))
        middle = road_map.add_path(across) if not forward else crossing.path
        last = road_map.add_path(resample(np.concatenate([across[-1:], leave])))
        return road_map.add_route(Route((first, middle, last), TYPE_PEDESTRIAN, crossing.movement, slot=1))
    walkway = road_map.walkways[int(rng.integers(len(road_map.walkways)))]
    length = steps(rng.uniform(25, 90))
    start = int(rng.integers(0, max(1, len(walkway) - length)))
    piece = walkway[start : start + length + 1]
    if rng.random() < 0.5:
        piece = piece[::-1]
    return road_map.add_route(Route((road_map.add_path(piece),), TYPE_PEDESTRIAN))


def _routes_on_path(road_map: RoadMap) -> dict[tuple[int, int], list[int]]:
    """The routes through each (path, agent type)."""
    routes_on_path: dict[tuple[int, int], list[int]] = {}
    for index, route in enumerate(road_map.routes):
        for path in route.paths:
            routes_on_path.setdefault((path, route.kind), []).append(index)
    return routes_on_path


def _is_cyclist(
    rng: np.random.Generator, traffic: Traffic, vehicle_routes: list[int], cyclist_routes: list[int]
) -> bool:
    """Whether the next agent on a lane is a cyclist: always on a bike lane, sometimes where both may ride."""
    return bool(cyclist_routes) and (not vehicle_routes or rng.random() < traffic.cyclist_share)


def _lane_rate(rng: np.random.Generator, road_map: RoadMap, traffic: Traffic, path_index: int,
               vehicle_routes: list[int], cyclist_routes: list[int], lights: np.ndarray) -> tuple[float, int]:
    """A lane's arrivals per second, and how many vehicles stand queued at its end at the start: behind
    a red light or a stop sign, where the lane's first route enters its movement."""
    rate = float(rng.uniform(*traffic.vehicle_rate))
    if not vehicle_routes:
        rate *= traffic.cyclist_share * 3
    queued = 0
    route = road_map.routes[(vehicle_routes or cyclist_routes)[0]]
    movement = route.movement
    if movement >= 0 and route.paths.index(path_index) == 0:
        control = road_map.movements[movement].control
        if control == roads.STOP_SIGN:
            rate *= 0.35  # an all-way stop lets a car through every few seconds, all arms together
        red = control == roads.SIGNAL and lights[movement] not in roads.GO_STATES
        if red or control == roads.STOP_SIGN:
            queued = int(rng.poisson(rate * float(rng.uniform(0, 30) if red else 8.0)))
    elif movement < 0:
        rate *= 2.0  # free-flowing roads carry more than a light's share of green
    return rate, queued


def _fill_lane(rng: np.random.Generator, agents: _Agents, road_map: RoadMap, traffic: Traffic, path_index: int,
               vehicle_routes: list[int], cyclist_routes: list[int], rate: float, queued: int) -> None:
    """Initial vehicles and cyclists on one lane, from its end back: `queued` standing, then the others
    moving at gaps drawn from the lane's `rate`, until the lane is full."""
    limit = road_map.speed_limit
    position = road_map.paths[path_index].length - 0.6  # front of the next vehicle, counting back from the end
    while True:
        is_cyclist = _is_cyclist(rng, traffic, vehicle_routes, cyclist_routes)
        kind = TYPE_CYCLIST if is_cyclist else TYPE_VEHICLE
        shape, idm = _draw(rng, kind, limit)
        if queued > 0:
            speed = 0.0
            queued -= 1
        else:
            speed = min(idm[0], limit)
            position -= float(rng.exponential(speed / rate))
        centre = position - shape[0] / 2
        if centre - shape[0] / 2 < 0.5:
            break
        route = _choose(rng, cyclist_routes if is_cyclist else vehicle_routes, road_map)
        along = _route_starts(road_map, road_map.routes[route])[road_map.routes[route].paths.index(path_index)]
        agents.add(route, kind, shape, idm, _lateral(rng, kind, road_map.routes[route], road_map),
                   along + centre, speed, 0, -1)
        position = centre - shape[0] / 2 - idm[4] - speed * idm[1] * float(rng.uniform(0.9, 1.3))


def _initial_vehicles(rng: np.random.Generator, agents: _Agents, road_map: RoadMap, traffic: Traffic,
                      routes_on_path: dict[tuple[int, int], list[int]]) -> dict[int, float]:
    """Initial vehicles and cyclists, lane by lane, queued behind a red light or stop sign at its end;
    returns the arrival rate of each lane that has routes."""
    lights = road_map.light_states(1)[0]
    rates = {}
    for path_index, path in enumerate(road_map.paths):
        if path.lane_id < 0 or path.connector:
            continue
        vehicle_routes = routes_on_path.get((path_index, TYPE_VEHICLE), [])
        cyclist_routes = routes_on_path.get((path_index, TYPE_CYCLIST), [])
        if not vehicle_routes and not cyclist_routes:
            continue
        rate, queued = _lane_rate(rng, road_map, traffic, path_index, vehicle_routes, cyclist_routes, lights)
        rates[path_index] = rate
        _fill_lane(rng, agents, road_map, traffic, path_index, vehicle_routes, cyclist_routes, rate, queued)
    return rates


def _initial_pedestrians(rng: np.random.Generator, agents: _Agents, road_map: RoadMap, rate: float) -> None:
    """Initial pedestrians, anywhere on their routes but on a crosswalk (they would not have started)."""
    for _ in range(int(rng.poisson(rate * 25))):
        route = pedestrian_route(rng, road_map)
        shape, idm = _draw(rng, TYPE_PEDESTRIAN, road_map.speed_limit)
        starts = _route_starts(road_map, road_map.routes[route])
        position = float(rng.uniform(0.5, 0.75 * starts[-1]))
        if len(starts) > 3 and starts[1] - shape[0] < position < starts[2] + shape[0]:
            position = max(starts[1] - shape[0] / 2 - float(rng.uniform(0.3, 4.0)), 0.3)
        agents.add(route, TYPE_PEDESTRIAN, shape, idm, _lateral(rng, TYPE_PEDESTRIAN, road_map.routes[route], road_map),
                   position, idm[0], 0, -1)


def _vehicle_arrivals(rng: np.random.Generator, agents: _Agents, road_map: RoadMap, traffic: Traffic,
                      routes_on_path: dict[tuple[int, int], list[int]], rates: dict[int, float],
                      horizon: float) -> int:
    """Vehicles and cyclists arriving within `horizon` seconds, one entry queue per entry lane;
    returns the number of queues."""
    limit = road_map.speed_limit
    queue = 0
    for path_index, path in enumerate(road_map.paths):
        if not path.entry or path_index not in rates:
            continue
        vehicle_routes = routes_on_path.get((path_index, TYPE_VEHICLE), [])
        cyclist_routes = routes_on_path.get((path_index, TYPE_CYCLIST), [])
        times = np.cumsum(rng.exponential(1.0 / rates[path_index], size=int(rates[path_index] * horizon * 2) + 4))
        for time in times[times < horizon]:
            is_cyclist = _is_cyclist(rng, traffic, vehicle_routes, cyclist_routes)
            kind = TYPE_CYCLIST if is_cyclist else TYPE_VEHICLE
            shape, idm = _draw(rng, kind, limit)
            route = _choose(rng, cyclist_routes if is_cyclist else vehicle_routes, road_map)
            agents.add(route, kind, shape, idm, _lateral(rng, kind, road_map.routes[route], road_map),
                       shape[0] / 2, min(idm[0], limit), int(time / STEP_SECONDS), queue)
        queue += 1
    return queue


def _pedestrian_arrivals(rng: np.random.Generator, agents: _Agents, road_map: RoadMap, rate: float, horizon: float,
                         queue: int) -> None:
    """Pedestrians coming out of doorways within `horizon` seconds, each its own queue from `queue` on."""
    arrivals = np.cumsum(rng.exponential(1.0, size=int(rate * horizon * 2) + 2)) / max(rate, 1e-9)
    for time in arrivals[arrivals < horizon]:
        route = pedestrian_route(rng, road_map)
        shape, idm = _draw(rng, TYPE_PEDESTRIAN, road_map.speed_limit)
        agents.add(route, TYPE_PEDESTRIAN, shape, idm, _lateral(rng, TYPE_PEDESTRIAN, road_map.routes[route], road_map),
                   0.3, idm[0], int(time / STEP_SECONDS), queue)
        queue += 1


def populate(rng: np.random.Generator, road_map: RoadMap, traffic: Traffic, num_steps: int) -> Population:
    """Draws the agents of a scene simulated for `num_steps` steps (warm-up included)."""
    agents = _Agents()
    horizon = num_steps * STEP_SECONDS
    routes_on_path = _routes_on_path(road_map)
    rates = _initial_vehicles(rng, agents, road_map, traffic, routes_on_path)
    pedestrian_rate = float(rng.uniform(*traffic.pedestrian_rate)) if road_map.walkways else 0.0
    _initial_pedestrians(rng, agents, road_map, pedestrian_rate)
    # Arrivals: vehicles and cyclists queue per entry lane, pedestrians come out of doorways.
    queue = _vehicle_arrivals(rng, agents, road_map, traffic, routes_on_path, rates, horizon)
    _pedestrian_arrivals(rng, agents, road_map, pedestrian_rate, horizon, queue)
    return agents.population()


def parked_cars(rng: np.random.Generator, road_map: RoadMap, traffic: Traffic) -> tuple[np.ndarray, np.ndarray]:
    """Cars in some of the kerbside parking spots: poses [K, 3] (x, y, heading), shapes [K, 3]."""
    share = float(rng.uniform(*traffic.parked_share))
    taken = rng.random(len(road_map.parking)) < share
    poses = road_map.parking[taken]
    shapes = np.array([_vehicle(rng, road_map.speed_limit)[0] for _ in range(len(poses))]).reshape(-1, 3)
    shapes[:, 0] = np.minimum(shapes[:, 0], 5.6)  # no trucks in a 6-7 m spot
    return poses, shapes

