"""The traffic simulation: every agent moves along its route under the Intelligent Driver Model.

Agents live in path coordinates (distance `s` along their route), which makes the step cheap and the
motion exact on lanes. Per 0.1 s step, for all agents of a batch of scenes at once:

- the leader: the nearest agent ahead on the same lane, or on the next lanes of the route. Near both
  ends of a connector an agent queues with the lane it leaves or joins, so agents that diverge onto
  different connectors, or merge from them, still keep their distance;
- movements (junction connectors, crossing lanes, crosswalks): an agent asks for its movement when it
  comes close and its control allows (green, or amber too near to stop; at a stop sign once it has
  stood at the line), and gets it when no conflicting movement is in use and no earlier asker of a
  conflicting one could go now or has waited 3 s. Until then its stop point is an obstacle;
- desired speed is capped by a curvature profile of the route (slow in turns, braking before them);
- IDM acceleration with a jerk limit on speeding up, a hard deceleration cap, and a hard no-overlap
  constraint; arrivals enter at their entry lane once there is room.

Scenes in a batch never interact, and the step uses only IEEE-exact arithmetic (+, -, *, /, sqrt,
comparisons, sorting), so a scene's result does not depend on which scenes it was batched with.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterable

import numpy as np

from ofmpnet.data.scene import STEP_SECONDS, TYPE_PEDESTRIAN
from ofmpnet.sim import roads
from ofmpnet.sim.agents import Population
from ofmpnet.sim.roadmap import ALIAS_METRES, SPACING, RoadMap

MAX_DECELERATION = 7.0  # m/s^2
JERK = 4.0  # m/s^3, the most acceleration may rise per second
LATERAL_ACCELERATION = 2.0  # m/s^2 in curves
PROFILE_DECELERATION = 1.5  # m/s^2 when slowing for a curve
_PATIENCE = 30  # steps an agent waits for its movement before it has right of way over later askers
_LANE_KEY = 4096.0  # sort key of a lane; positions on it are far smaller
_SLOTS = 5  # route path slots (routes have at most 3 paths), padded for look-ahead
_BIG = np.iinfo(np.int64).max
_GO = np.isin(np.arange(9), roads.GO_STATES)
_CAUTION = np.isin(np.arange(9), roads.CAUTION_STATES)


@dataclasses.dataclass
class Trajectories:
    """One scene's agents at the recorded steps: position along the route, speed, acceleration, and
    whether the agent is on the map; [T, N] arrays."""

    s: np.ndarray
    v: np.ndarray
    a: np.ndarray
    active: np.ndarray


def route_polyline(road_map: RoadMap, route: int) -> np.ndarray:
    """A route's paths joined into one polyline [n, 2]."""
    parts = [road_map.paths[p].points for p in road_map.routes[route].paths]
    return np.concatenate([parts[0]] + [part[1:] for part in parts[1:]])


def speed_profiles(lines: list[np.ndarray]) -> list[np.ndarray]:
    """Highest comfortable speed every SPACING metres along each polyline: the curvature limit, and
    braking at PROFILE_DECELERATION ahead of it. All polylines at once (they are independent)."""
    if not lines:
        return []
    points = np.concatenate(lines)
    sizes = np.array([len(line) for line in lines])
    ends = np.cumsum(sizes)
    delta = np.diff(points, axis=0)
    seg = np.hypot(delta[:, 0], delta[:, 1])
    seg[ends[:-1] - 1] = 0.0  # no segment from one polyline to the next
    heading = np.arctan2(delta[:, 1], delta[:, 0])
    turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
    curvature = np.zeros(len(points))
    curvature[1:-1] = turn / np.maximum((seg[1:] + seg[:-1]) / 2, 1e-3)
    starts = ends - sizes
    curvature[starts] = curvature[ends - 1] = 0.0  # the turn across a join is not a curve
    window = 9  # smoothing over 4.5 m; zero padding keeps each polyline's curves to itself
    place = np.arange(len(points)) + np.repeat(np.arange(len(lines)) * window, sizes)
    padded = np.zeros(len(points) + len(lines) * window)
    padded[place] = curvature
    curvature = np.convolve(padded, np.ones(window) / window, mode="same")[place]
    # Each polyline's arc length, laid end to end with a gap, so one interpolation serves all.
    along = np.concatenate([[0.0], np.cumsum(seg)])
    lengths = along[ends - 1] - along[starts]
    cells = (lengths / SPACING).astype(np.int64) + 2
    base = along[starts] + np.arange(len(lines)) * 10.0
    along = along + np.repeat(np.arange(len(lines)) * 10.0, sizes)
    local = np.concatenate([np.arange(n) * SPACING for n in cells])
    grid = np.repeat(base, cells) + np.minimum(local, np.repeat(lengths, cells))
    limit = np.sqrt(LATERAL_ACCELERATION / np.maximum(np.interp(grid, along, curvature), 1e-5))
    reach = limit * limit + 2 * PROFILE_DECELERATION * local
    # Running minimum from each polyline's end back to its start: later polylines (first in reverse)
    # are shifted far below, so no minimum carries over from one into the next.
    shift = np.repeat(np.arange(len(lines)), cells[::-1]) * 1e8
    allowed = (np.minimum.accumulate(reach[::-1] - shift) + shift)[::-1] - 2 * PROFILE_DECELERATION * local
    return np.split(np.sqrt(np.maximum(allowed, 0.0)), np.cumsum(cells)[:-1])


def _bases(counts: Iterable[int]) -> list[int]:
    """Where each scene's items start when those of all scenes are numbered together, and the total."""
    return list(itertools.accumulate(counts, initial=0))


def _num_queues(population: Population) -> int:
    """How many entry queues a scene's arrivals wait in."""
    return int(population.queue.max()) + 1 if population.size and population.queue.max() >= 0 else 0


@dataclasses.dataclass
class _State:
    """What one step hands the next, per agent of a batch: position along the route, speed, acceleration,
    whether it is on the map, its movement phase (0 approaching, 1 granted or already on it, 2 done or
    none), the step it first asked for the movement (-1: not asking), its amber decision and whether it
    has stood at a stop line; per entry queue, how many have entered and the last to enter (-1: none)."""

    s: np.ndarray
    v: np.ndarray
    acc: np.ndarray
    active: np.ndarray
    phase: np.ndarray
    request: np.ndarray
    yellow_go: np.ndarray
    yellow_seen: np.ndarray
    halted: np.ndarray
    pointer: np.ndarray
    last: np.ndarray

    @classmethod
    def initial(cls, batch: _Batch) -> _State:
        """The state at step 0: initial agents where they start, arrivals not yet on the map."""
        s, half, n = batch.start.copy(), batch.half, batch.n
        return cls(
            s=s,
            v=batch.start_speed.copy(),
            acc=np.zeros(n),
            active=(batch.queue < 0) & (batch.arrival <= 0),
            phase=np.where(~batch.has_movement | (s - half >= batch.clear), 2, np.where(s + half > batch.stop, 1, 0)),
            request=np.full(n, -1, dtype=np.int64),
            yellow_go=np.zeros(n, bool),
            yellow_seen=np.zeros(n, bool),
            halted=np.zeros(n, bool),
            pointer=np.zeros(batch.num_queues, dtype=np.int64),
            last=np.full(batch.num_queues, -1, dtype=np.int64),
        )

    def advance(self, new_s: np.ndarray, new_v: np.ndarray, route_length: np.ndarray) -> None:
        """Agents on the map move on to `new_s` at `new_v`; those past their route's end leave it."""
        self.acc = np.where(self.active, (new_v - self.v) / STEP_SECONDS, 0.0)
        self.s = np.where(self.active, new_s, self.s)
        self.v = np.where(self.active, new_v, self.v)
        self.active = self.active & (self.s <= route_length)


class _Batch:
    """Flat arrays of a batch of scenes: paths, routes and movements renumbered globally, and per-agent
    copies of everything the step reads about the agent's route."""

    def __init__(self, scenes: list[tuple[RoadMap, Population]], num_steps: int) -> None:
        maps = [road_map for road_map, _ in scenes]
        path_base = _bases(len(road_map.paths) for road_map in maps)
        movement_base = _bases(len(road_map.movements) for road_map in maps)
        self._flatten_paths(maps, path_base)
        self._flatten_movements(maps, movement_base, num_steps)
        route_rows = self._flatten_routes(maps, path_base, movement_base)
        self._flatten_agents(scenes, route_rows)
        self._derive_step_inputs()

    def _flatten_paths(self, maps: list[RoadMap], path_base: list[int]) -> None:
        """Path lengths, and which paths are connectors with the lanes before and after them."""
        path_len, connector, parent, child = [], [], [], []
        for road_map, base in zip(maps, path_base):
            links_parent, links_child = {}, {}
            for route in road_map.routes:
                for a, b in zip(route.paths, route.paths[1:]):
                    links_child[a], links_parent[b] = b, a
            for index, path in enumerate(road_map.paths):
                path_len.append(path.length)
                connector.append(path.connector and index in links_parent and index in links_child)
                parent.append(base + links_parent.get(index, index))
                child.append(base + links_child.get(index, index))
        self.num_paths = path_base[-1]
        self.path_len = np.array(path_len)
        self.connector = np.array(connector, dtype=bool)
        self.parent = np.array(parent, dtype=np.int64)
        self.child = np.array(child, dtype=np.int64)
        self.alias = np.minimum(ALIAS_METRES, self.path_len / 2)

    def _flatten_movements(self, maps: list[RoadMap], movement_base: list[int], num_steps: int) -> None:
        """Light states per step, control and conflicts of every movement (one FREE one past the last)."""
        states, control, conflicts, zones, crosswalk = [], [], [], [], []
        for road_map, base in zip(maps, movement_base):
            states.append(road_map.light_states(num_steps))
            control += [m.control for m in road_map.movements]
            conflicts.append(road_map.conflicts + base)
            zones.append(road_map.conflict_zones)
            crosswalk += [m.pedestrian for m in road_map.movements]
        total = movement_base[-1]
        self.states = np.concatenate(states, axis=1) if total else np.zeros((num_steps, 1), np.int8)
        self.control = np.array(control + [roads.FREE], dtype=np.int64)
        self.conflicts = np.concatenate(conflicts).astype(np.int64)
        self.zones = np.concatenate(zones)
        self.crosswalk = np.array(crosswalk + [False], dtype=bool)
        # Conflicts with a crosswalk, grouped by crosswalk: a pedestrian on it blocks only the
        # movements whose zone it has not yet walked past.
        to_crosswalk = (
            np.flatnonzero(self.crosswalk[self.conflicts[:, 1]]) if len(self.conflicts) else np.zeros(0, np.int64)
        )
        self.walk_pairs = to_crosswalk[np.argsort(self.conflicts[to_crosswalk, 1], kind="stable")]
        counts = np.bincount(self.conflicts[self.walk_pairs, 1], minlength=max(total, 1))
        self.walk_pair_count = counts
        self.walk_pair_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.num_movements = max(total, 1)

    def _flatten_routes(self, maps: list[RoadMap], path_base: list[int], movement_base: list[int]) -> list[tuple]:
        """Per route: its paths and where they start, length, movement with its stop and clear points
        and direction, and its speed profile's place in `self.profile`."""
        route_rows, profiles, profile_offset = [], [], 0
        for road_map, first_path, first_movement in zip(maps, path_base, movement_base):
            driven = [i for i, route in enumerate(road_map.routes) if route.kind != TYPE_PEDESTRIAN]
            # Pedestrians walk far below any curve's limit.
            route_profiles = dict.fromkeys(range(len(road_map.routes)), np.full(1, np.inf))
            route_profiles.update(zip(driven, speed_profiles([route_polyline(road_map, i) for i in driven])))
            for index, route in enumerate(road_map.routes):
                lengths = [road_map.paths[p].length for p in route.paths]
                starts = np.full(_SLOTS, np.inf)
                starts[: len(lengths)] = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
                paths = np.full(_SLOTS, -1, dtype=np.int64)
                paths[: len(lengths)] = np.array(route.paths) + first_path
                if route.movement >= 0:
                    stop, clear = starts[route.slot], starts[route.slot] + lengths[route.slot]
                    movement = route.movement + first_movement
                    # Pedestrians may walk a crosswalk against its path's direction.
                    forward = route.paths[route.slot] == road_map.movements[route.movement].path
                else:
                    stop, clear, movement, forward = np.inf, -np.inf, -1, True
                profile = route_profiles[index]
                route_rows.append(
                    (paths, starts, sum(lengths), movement, stop, clear, forward, profile_offset, len(profile))
                )
                profiles.append(profile)
                profile_offset += len(profile)
        self.profile = np.concatenate(profiles)
        return route_rows

    def _flatten_agents(self, scenes: list[tuple[RoadMap, Population]], route_rows: list[tuple]) -> None:
        """Every agent's parameters, its entry queue, and its copy of its route's row."""
        populations = [population for _, population in scenes]
        route_base = _bases(len(road_map.routes) for road_map, _ in scenes)
        agent_base = _bases(population.size for population in populations)
        queue_base = _bases(_num_queues(population) for population in populations)
        self.scene_agents = [slice(start, end) for start, end in zip(agent_base, agent_base[1:])]

        def agents(name: str) -> np.ndarray:
            return np.concatenate([getattr(population, name) for population in populations])

        route = np.concatenate([population.route + base for population, base in zip(populations, route_base)])
        self.queue = np.concatenate([
            np.where(population.queue >= 0, population.queue + base, -1)
            for population, base in zip(populations, queue_base)
        ])
        self.n = len(route)
        self.kind, self.half = agents("kind"), agents("length") / 2
        self.v0, self.headway, self.accel = agents("desired_speed"), agents("headway"), agents("acceleration")
        self.decel, self.min_gap = agents("deceleration"), agents("min_gap")
        self.start, self.start_speed, self.arrival = agents("start"), agents("start_speed"), agents("arrival")
        # Route columns, then each agent's copy of its route's.
        paths, starts, length, movement, stop, clear, forward, offset, size = zip(*route_rows)
        self.paths, self.starts = np.stack(paths)[route], np.stack(starts)[route]
        self.length, self.stop, self.clear = np.array(length)[route], np.array(stop)[route], np.array(clear)[route]
        self.movement, self.forward = np.array(movement, dtype=np.int64)[route], np.array(forward, dtype=bool)[route]
        self.profile_offset = np.array(offset, dtype=np.int64)[route]
        self.profile_len = np.array(size, dtype=np.int64)[route]
        self.pedestrian = self.kind == TYPE_PEDESTRIAN
        self.num_queues = num_queues = queue_base[-1]
        order = np.argsort(np.where(self.queue >= 0, self.queue, num_queues), kind="stable")
        counts = np.bincount(self.queue[self.queue >= 0], minlength=num_queues)
        self.queue_first = order[np.concatenate([[0], np.cumsum(counts)[:-1]])] if num_queues else np.zeros(0, np.int64)
        self.queue_count = counts

    def _derive_step_inputs(self) -> None:
        """What every step reads and no step changes: flat route indices, each agent's movement (0 where
        it has none) and its control, how near its stop point it asks for it, IDM's braking term."""
        self.rows = np.arange(self.n)
        self.flat = self.rows * _SLOTS
        self.paths_flat, self.starts_flat = self.paths.ravel(), self.starts.ravel()
        self.root = 2 * np.sqrt(self.accel * self.decel)
        self.has_movement = self.movement >= 0
        self.movement_index = np.maximum(self.movement, 0)
        control = self.control[np.where(self.has_movement, self.movement, -1)]
        self.signal, self.stop_sign = control == roads.SIGNAL, control == roads.STOP_SIGN
        self.window = np.where(self.pedestrian, 1.5, 4.0)
        self.solo_lane = self.num_paths + self.rows  # a lane of its own for each agent no one follows
        self.pairs_from, self.pairs_to = self.conflicts[:, 0], self.conflicts[:, 1]

    def _blocked_by_walkers(self, walkers: np.ndarray, s: np.ndarray, movement: np.ndarray) -> np.ndarray:
        """bool [movements]: those whose conflict zone on a crosswalk some pedestrian on it has not
        yet walked past."""
        crossing = movement[walkers]
        count = self.walk_pair_count[crossing]
        offsets = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        pair = self.walk_pairs[np.repeat(self.walk_pair_start[crossing], count) + offsets]
        walked = s[walkers] - self.stop[walkers]
        forward = self.forward[walkers]
        at = np.where(forward, walked, self.clear[walkers] - self.stop[walkers] - walked)
        at, forward, half = np.repeat(at, count), np.repeat(forward, count), np.repeat(self.half[walkers], count)
        ahead = np.where(forward, at - half <= self.zones[pair, 1], at + half >= self.zones[pair, 0])
        return np.bincount(self.conflicts[pair[ahead], 0], minlength=self.num_movements) > 0

    def run(self, num_steps: int, warmup: int) -> list[Trajectories]:
        state = _State.initial(self)
        recorded = num_steps - warmup
        out_s, out_v, out_a = (np.zeros((recorded, self.n)) for _ in range(3))
        out_active = np.zeros((recorded, self.n), bool)
        for t in range(num_steps):
            if self.num_queues:
                self._enter(state, t)
            key_lane, key_at, chain = self._lane_keys(state)
            gap, lead_speed = self._leaders(state, key_lane, key_at, chain)
            asking, permit, gap_stop = self._requests(state, t)
            obstacle = self._grants(state, t, asking, permit, gap_stop)
            new_s, new_v = self._drive(state, gap, lead_speed, obstacle)
            if t >= warmup:
                out_s[t - warmup], out_v[t - warmup], out_a[t - warmup] = state.s, state.v, state.acc
                out_active[t - warmup] = state.active
            state.advance(new_s, new_v, self.length)
        return [
            Trajectories(out_s[:, part], out_v[:, part], out_a[:, part], out_active[:, part])
            for part in self.scene_agents
        ]

    def _enter(self, state: _State, t: int) -> None:
        """Arrivals enter their entry lane, one per queue and step, once the last one has moved on."""
        s, v, half, pointer, last = state.s, state.v, self.half, state.pointer, state.last
        waiting = pointer < self.queue_count
        candidate = self.queue_first + np.minimum(pointer, np.maximum(self.queue_count - 1, 0))
        previous = np.maximum(last, 0)
        ahead = (last >= 0) & state.active[previous]
        room = ~ahead | (
            s[previous] - half[previous] - 2 * half[candidate] >= self.min_gap[candidate] + 0.8 * v[previous]
        )
        enter = waiting & (self.arrival[candidate] <= t) & room
        entering = candidate[enter]
        state.active[entering] = True
        s[entering] = self.start[entering]
        v[entering] = np.where(
            ahead, np.minimum(self.start_speed[candidate], v[previous]), self.start_speed[candidate]
        )[enter]
        last[enter] = entering
        pointer[enter] += 1

    def _lane_keys(self, state: _State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each agent's lane for finding leaders and its position on it, connector ends aliased to the
        lane before or after (a lane of its own off the map or on foot), and that lane's route slot."""
        s = state.s
        slot = (s >= self.starts[:, 1]).astype(np.int64) + (s >= self.starts[:, 2])
        lane = self.paths_flat[self.flat + slot]
        along = s - self.starts_flat[self.flat + slot]
        lane_len = self.path_len[lane]
        is_connector = self.connector[lane]
        alias_start = is_connector & (along < self.alias[lane])
        alias_end = is_connector & ~alias_start & (along > lane_len - self.alias[lane])
        key_lane = np.where(alias_start, self.parent[lane], np.where(alias_end, self.child[lane], lane))
        key_at = np.where(
            alias_start, along + self.path_len[self.parent[lane]], np.where(alias_end, along - lane_len, along)
        )
        chain = slot - alias_start + alias_end
        key_lane = np.where(state.active & ~self.pedestrian, key_lane, self.solo_lane)
        return key_lane, key_at, chain

    def _leaders(
        self, state: _State, key_lane: np.ndarray, key_at: np.ndarray, chain: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Gap to the leader and its speed: the next agent on the same lane, else the first on the
        route's next lanes (no leader: an infinite gap)."""
        n, s, v, half = self.n, state.s, state.v, self.half
        order = np.argsort(key_lane * _LANE_KEY + key_at, kind="stable")  # key_at stays within +-_LANE_KEY/2
        sorted_lane = key_lane[order]
        same = sorted_lane[1:] == sorted_lane[:-1]
        leader = np.full(n, -1, dtype=np.int64)
        leader[order[:-1][same]] = order[1:][same]
        first = np.full(self.num_paths + n, -1, dtype=np.int64)
        heads = np.concatenate([[True], ~same]) if n else np.zeros(0, bool)
        first[sorted_lane[heads]] = order[heads]
        found = leader >= 0
        other = np.maximum(leader, 0)
        gap = np.where(found, key_at[other] - key_at - half - half[other], np.inf)
        lead_speed = v[other]
        for step in (1, 2):
            index = self.flat + np.minimum(chain + step, _SLOTS - 1)
            next_lane = self.paths_flat[index]
            head = np.where(next_lane >= 0, first[np.maximum(next_lane, 0)], -1)
            use = ~found & (head >= 0) & state.active & ~self.pedestrian
            head = np.maximum(head, 0)
            gap = np.where(use, self.starts_flat[index] + key_at[head] - s - half - half[head], gap)
            lead_speed = np.where(use, v[head], lead_speed)
            found |= use
        return gap, lead_speed

    def _requests(self, state: _State, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Who asks for its movement now (near its stop point, its control allowing), whether the control
        allows, and the gap to the stop point; updates the amber decisions, halts and request steps."""
        v = state.v
        light = self.states[t][self.movement_index]
        green, caution = _GO[light] & self.signal, _CAUTION[light] & self.signal
        gap_stop = self.stop - state.s - self.half
        approaching = state.active & (state.phase == 0)
        state.yellow_go = np.where(
            caution & ~state.yellow_seen, v * v > 6.0 * np.maximum(gap_stop, 0.1), state.yellow_go & caution
        )
        state.yellow_seen = caution
        state.halted |= approaching & (v < 0.2) & (gap_stop < 3.0)
        permit = np.where(
            self.signal, green | (caution & state.yellow_go), np.where(self.stop_sign, state.halted, True)
        )
        asking = approaching & self.has_movement & permit & (gap_stop < self.window + 3.0 * v * ~self.pedestrian)
        state.request = np.where(asking, np.where(state.request < 0, t, state.request), -1)
        return asking, permit, gap_stop

    def _grants(
        self, state: _State, t: int, asking: np.ndarray, permit: np.ndarray, gap_stop: np.ndarray
    ) -> np.ndarray:
        """Grants movements in order of request and releases them (updating the phases); returns each
        agent's distance to the stop point it has to keep behind (infinite where none)."""
        s, half, movement, request = state.s, self.half, self.movement_index, state.request
        granted = state.active & (state.phase == 1)
        in_use = np.zeros(self.num_movements)
        in_use[movement[granted & ~self.pedestrian]] = 1.0
        blocked = np.bincount(self.pairs_from, weights=in_use[self.pairs_to], minlength=self.num_movements) > 0
        walkers = np.flatnonzero(granted & self.pedestrian)
        if len(walkers):
            blocked |= self._blocked_by_walkers(walkers, s, movement)
        free = asking & ~blocked[movement]
        # Rivals: earlier askers that could go now, or that have waited long (so a stream of
        # pedestrians or turning cars cannot starve them).
        rivals = free | (asking & (t - request >= _PATIENCE))
        key = request * self.n + self.rows
        earliest = np.full(self.num_movements, _BIG, dtype=np.int64)
        np.minimum.at(earliest, movement[rivals], key[rivals])
        rival = np.full(self.num_movements, _BIG, dtype=np.int64)
        np.minimum.at(rival, self.pairs_from, earliest[self.pairs_to])
        phase = np.where(free & (rival[movement] > key), 1, state.phase)
        phase = np.where((phase == 1) & self.signal & (gap_stop > 0) & ~permit, 0, phase)
        state.phase = np.where((phase == 1) & (s - half > self.clear), 2, phase)
        return np.where(state.active & self.has_movement & (state.phase == 0), gap_stop, np.inf)

    def _drive(
        self, state: _State, gap: np.ndarray, lead_speed: np.ndarray, obstacle: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """New positions and speeds under the Intelligent Driver Model, capped by the route's speed
        profile, the jerk and deceleration limits, and never into the leader or past the stop point."""
        s, v, dt = state.s, state.v, STEP_SECONDS
        min_gap, headway, root = self.min_gap, self.headway, self.root
        profile_at = self.profile_offset + np.minimum((s * (1 / SPACING)).astype(np.int64), self.profile_len - 1)
        desired = np.maximum(np.minimum(self.v0, self.profile[profile_at]), 0.5)
        ratio = v / desired
        ratio *= ratio
        want_leader = min_gap + np.maximum(0.0, v * headway + v * (v - lead_speed) / root)
        want_stop = min_gap + np.maximum(0.0, v * headway + v * v / root)
        near_leader = want_leader / np.maximum(gap, 0.1)
        near_stop = want_stop / np.maximum(obstacle, 0.1)
        interaction = np.maximum(near_leader * near_leader, near_stop * near_stop)
        wanted = self.accel * (1.0 - ratio * ratio - interaction)
        new_acc = np.maximum(np.minimum(wanted, state.acc + JERK * dt), np.maximum(-MAX_DECELERATION, -v / dt))
        new_v = np.maximum(v + new_acc * dt, 0.0)
        new_s = s + (v + new_v) * (dt / 2)
        room = np.minimum(gap, obstacle) - 0.05
        over = new_s - s > room
        new_s = np.where(over, s + np.maximum(room, 0.0), new_s)
        new_v = np.where(over, np.minimum(new_v, np.where(obstacle < gap, 0.0, lead_speed)), new_v)
        return new_s, new_v


def simulate(scenes: list[tuple[RoadMap, Population]], num_steps: int, warmup: int) -> list[Trajectories]:
    """Simulates each (map, population) for `num_steps` steps and returns the last num_steps - warmup."""
    if not 0 <= warmup < num_steps:
        raise ValueError(f"warmup must be in [0, num_steps), got {warmup} of {num_steps}")
    return _Batch(scenes, num_steps).run(num_steps, warmup)
