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

import numpy as np

from ofmpnet.data.scene import STEP_SECONDS, TYPE_PEDESTRIAN
from ofmpnet.sim import roads
from ofmpnet.sim.agents import Population
from ofmpnet.sim.roads import SPACING, RoadMap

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


class _Batch:
    """Flat arrays of a batch of scenes: paths, routes and movements renumbered globally, and per-agent
    copies of everything the step reads about the agent's route."""

    def __init__(self, scenes: list[tuple[RoadMap, Population]], num_steps: int) -> None:
        path_len, connector, parent, child = [], [], [], []
        route_rows, agent_parts, states, control, conflicts, zones, crosswalk = [], [], [], [], [], [], []
        profiles, profile_offset = [], 0
        path_base = route_base = movement_base = agent_base = queue_base = 0
        self.scene_agents = []
        for road_map, population in scenes:
            links_parent, links_child = {}, {}
            for route in road_map.routes:
                for a, b in zip(route.paths, route.paths[1:]):
                    links_child[a], links_parent[b] = b, a
            for index, path in enumerate(road_map.paths):
                path_len.append(path.length)
                connector.append(path.connector and index in links_parent and index in links_child)
                parent.append(path_base + links_parent.get(index, index))
                child.append(path_base + links_child.get(index, index))
            driven = [i for i, route in enumerate(road_map.routes) if route.kind != TYPE_PEDESTRIAN]
            # Pedestrians walk far below any curve's limit.
            route_profiles = dict.fromkeys(range(len(road_map.routes)), np.full(1, np.inf))
            route_profiles.update(zip(driven, speed_profiles([route_polyline(road_map, i) for i in driven])))
            for index, route in enumerate(road_map.routes):
                lengths = [road_map.paths[p].length for p in route.paths]
                starts = np.full(_SLOTS, np.inf)
                starts[: len(lengths)] = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
                paths = np.full(_SLOTS, -1, dtype=np.int64)
                paths[: len(lengths)] = np.array(route.paths) + path_base
                if route.movement >= 0:
                    stop, clear = starts[route.slot], starts[route.slot] + lengths[route.slot]
                    movement = route.movement + movement_base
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
            states.append(road_map.light_states(num_steps))
            control += [m.control for m in road_map.movements]
            conflicts.append(road_map.conflicts + movement_base)
            zones.append(road_map.conflict_zones)
            crosswalk += [m.pedestrian for m in road_map.movements]
            queue = np.where(population.queue >= 0, population.queue + queue_base, -1)
            agent_parts.append((population, population.route + route_base, queue))
            self.scene_agents.append(slice(agent_base, agent_base + population.size))
            path_base += len(road_map.paths)
            route_base += len(road_map.routes)
            movement_base += len(road_map.movements)
            agent_base += population.size
            queue_base += int(population.queue.max()) + 1 if population.size and population.queue.max() >= 0 else 0
        self.num_paths = path_base
        self.path_len = np.array(path_len)
        self.connector = np.array(connector, dtype=bool)
        self.parent = np.array(parent, dtype=np.int64)
        self.child = np.array(child, dtype=np.int64)
        self.alias = np.minimum(roads.ALIAS_METRES, self.path_len / 2)
        self.states = np.concatenate(states, axis=1) if movement_base else np.zeros((num_steps, 1), np.int8)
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
        counts = np.bincount(self.conflicts[self.walk_pairs, 1], minlength=max(movement_base, 1))
        self.walk_pair_count = counts
        self.walk_pair_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.num_movements = max(movement_base, 1)
        self.profile = np.concatenate(profiles)

        def agents(name: str) -> np.ndarray:
            return np.concatenate([getattr(part[0], name) for part in agent_parts])

        route = np.concatenate([part[1] for part in agent_parts])
        self.queue = np.concatenate([part[2] for part in agent_parts])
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
        self.num_queues = queue_base
        order = np.argsort(np.where(self.queue >= 0, self.queue, self.num_queues), kind="stable")
        counts = np.bincount(self.queue[self.queue >= 0], minlength=queue_base)
        self.queue_first = order[np.concatenate([[0], np.cumsum(counts)[:-1]])] if queue_base else np.zeros(0, np.int64)
        self.queue_count = counts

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
        n, dt = self.n, STEP_SECONDS
        rows = np.arange(n)
        flat = rows * _SLOTS
        paths_flat, starts_flat = self.paths.ravel(), self.starts.ravel()
        half, v0, headway, accel, min_gap = self.half, self.v0, self.headway, self.accel, self.min_gap
        root = 2 * np.sqrt(accel * self.decel)
        has_movement = self.movement >= 0
        movement = np.maximum(self.movement, 0)
        control = self.control[np.where(has_movement, self.movement, -1)]
        signal, stop_sign = control == roads.SIGNAL, control == roads.STOP_SIGN
        window = np.where(self.pedestrian, 1.5, 4.0)
        solo_lane = self.num_paths + rows
        pairs_from, pairs_to = self.conflicts[:, 0], self.conflicts[:, 1]

        s, v, acc = self.start.copy(), self.start_speed.copy(), np.zeros(n)
        active = (self.queue < 0) & (self.arrival <= 0)
        # Movement phase: 0 approaching, 1 granted (or already on it), 2 done or none.
        phase = np.where(~has_movement | (s - half >= self.clear), 2, np.where(s + half > self.stop, 1, 0))
        request = np.full(n, -1, dtype=np.int64)
        yellow_go = np.zeros(n, bool)
        yellow_seen = np.zeros(n, bool)
        halted = np.zeros(n, bool)
        pointer = np.zeros(self.num_queues, dtype=np.int64)
        last = np.full(self.num_queues, -1, dtype=np.int64)
        recorded = num_steps - warmup
        out_s, out_v, out_a = (np.zeros((recorded, n)) for _ in range(3))
        out_active = np.zeros((recorded, n), bool)

        for t in range(num_steps):
            # Arrivals enter their entry lane, one per queue and step, once the last one has moved on.
            if self.num_queues:
                waiting = pointer < self.queue_count
                candidate = self.queue_first + np.minimum(pointer, np.maximum(self.queue_count - 1, 0))
                previous = np.maximum(last, 0)
                ahead = (last >= 0) & active[previous]
                room = ~ahead | (
                    s[previous] - half[previous] - 2 * half[candidate] >= min_gap[candidate] + 0.8 * v[previous]
                )
                enter = waiting & (self.arrival[candidate] <= t) & room
                entering = candidate[enter]
                active[entering] = True
                s[entering] = self.start[entering]
                v[entering] = np.where(
                    ahead, np.minimum(self.start_speed[candidate], v[previous]), self.start_speed[candidate]
                )[enter]
                last[enter] = entering
                pointer[enter] += 1

            # Lanes, with connector ends aliased to the lane before or after.
            slot = (s >= self.starts[:, 1]).astype(np.int64) + (s >= self.starts[:, 2])
            lane = paths_flat[flat + slot]
            along = s - starts_flat[flat + slot]
            lane_len = self.path_len[lane]
            is_connector = self.connector[lane]
            alias_start = is_connector & (along < self.alias[lane])
            alias_end = is_connector & ~alias_start & (along > lane_len - self.alias[lane])
            key_lane = np.where(alias_start, self.parent[lane], np.where(alias_end, self.child[lane], lane))
            key_at = np.where(
                alias_start, along + self.path_len[self.parent[lane]], np.where(alias_end, along - lane_len, along)
            )
            chain = slot - alias_start + alias_end
            key_lane = np.where(active & ~self.pedestrian, key_lane, solo_lane)

            # Leaders: next on the same lane, else the first on the route's next lanes.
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
                index = flat + np.minimum(chain + step, _SLOTS - 1)
                next_lane = paths_flat[index]
                head = np.where(next_lane >= 0, first[np.maximum(next_lane, 0)], -1)
                use = ~found & (head >= 0) & active & ~self.pedestrian
                head = np.maximum(head, 0)
                gap = np.where(use, starts_flat[index] + key_at[head] - s - half - half[head], gap)
                lead_speed = np.where(use, v[head], lead_speed)
                found |= use

            # Movements: requests, grants in order of request, releases.
            light = self.states[t][movement]
            green, caution = _GO[light] & signal, _CAUTION[light] & signal
            gap_stop = self.stop - s - half
            approaching = active & (phase == 0)
            yellow_go = np.where(caution & ~yellow_seen, v * v > 6.0 * np.maximum(gap_stop, 0.1), yellow_go & caution)
            yellow_seen = caution
            halted |= approaching & (v < 0.2) & (gap_stop < 3.0)
            permit = np.where(signal, green | (caution & yellow_go), np.where(stop_sign, halted, True))
            asking = approaching & has_movement & permit & (gap_stop < window + 3.0 * v * ~self.pedestrian)
            request = np.where(asking, np.where(request < 0, t, request), -1)
            granted = active & (phase == 1)
            in_use = np.zeros(self.num_movements)
            in_use[movement[granted & ~self.pedestrian]] = 1.0
            blocked = np.bincount(pairs_from, weights=in_use[pairs_to], minlength=self.num_movements) > 0
            walkers = np.flatnonzero(granted & self.pedestrian)
            if len(walkers):
                blocked |= self._blocked_by_walkers(walkers, s, movement)
            free = asking & ~blocked[movement]
            # Rivals: earlier askers that could go now, or that have waited long (so a stream of
            # pedestrians or turning cars cannot starve them).
            rivals = free | (asking & (t - request >= _PATIENCE))
            key = request * n + rows
            earliest = np.full(self.num_movements, _BIG, dtype=np.int64)
            np.minimum.at(earliest, movement[rivals], key[rivals])
            rival = np.full(self.num_movements, _BIG, dtype=np.int64)
            np.minimum.at(rival, pairs_from, earliest[pairs_to])
            phase = np.where(free & (rival[movement] > key), 1, phase)
            phase = np.where((phase == 1) & signal & (gap_stop > 0) & ~permit, 0, phase)
            phase = np.where((phase == 1) & (s - half > self.clear), 2, phase)
            obstacle = np.where(active & has_movement & (phase == 0), gap_stop, np.inf)

            # Intelligent Driver Model, capped by the route's speed profile.
            profile_at = self.profile_offset + np.minimum((s * (1 / SPACING)).astype(np.int64), self.profile_len - 1)
            desired = np.maximum(np.minimum(v0, self.profile[profile_at]), 0.5)
            ratio = v / desired
            ratio *= ratio
            want_leader = min_gap + np.maximum(0.0, v * headway + v * (v - lead_speed) / root)
            want_stop = min_gap + np.maximum(0.0, v * headway + v * v / root)
            near_leader = want_leader / np.maximum(gap, 0.1)
            near_stop = want_stop / np.maximum(obstacle, 0.1)
            interaction = np.maximum(near_leader * near_leader, near_stop * near_stop)
            wanted = accel * (1.0 - ratio * ratio - interaction)
            new_acc = np.maximum(np.minimum(wanted, acc + JERK * dt), np.maximum(-MAX_DECELERATION, -v / dt))
            new_v = np.maximum(v + new_acc * dt, 0.0)
            new_s = s + (v + new_v) * (dt / 2)
            room = np.minimum(gap, obstacle) - 0.05
            over = new_s - s > room
            new_s = np.where(over, s + np.maximum(room, 0.0), new_s)
            new_v = np.where(over, np.minimum(new_v, np.where(obstacle < gap, 0.0, lead_speed)), new_v)

            if t >= warmup:
                out_s[t - warmup], out_v[t - warmup], out_a[t - warmup] = s, v, acc
                out_active[t - warmup] = active
            acc = np.where(active, (new_v - v) / dt, 0.0)
            s = np.where(active, new_s, s)
            v = np.where(active, new_v, v)
            active = active & (s <= self.length)
        return [
            Trajectories(out_s[:, part], out_v[:, part], out_a[:, part], out_active[:, part])
            for part in self.scene_agents
        ]


def simulate(scenes: list[tuple[RoadMap, Population]], num_steps: int, warmup: int) -> list[Trajectories]:
    """Simulates each (map, population) for `num_steps` steps and returns the last num_steps - warmup."""
    if not 0 <= warmup < num_steps:
        raise ValueError(f"warmup must be in [0, num_steps), got {warmup} of {num_steps}")
    return _Batch(scenes, num_steps).run(num_steps, warmup)
