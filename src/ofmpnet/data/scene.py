"""`Scene`: one WOMD scenario in memory, the single type every reader returns and every consumer takes.

Arrays follow the motion tf.Example layout (agent slots x 91 steps, 10 past + current + 80 future), so
a Scene read from either record format feeds the grids, features and writers the same way.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import ClassVar

import numpy as np

from ofmpnet.data.errors import OfmpnetDataError

NUM_PAST_STEPS = 10
NUM_FUTURE_STEPS = 80
NUM_STEPS = NUM_PAST_STEPS + 1 + NUM_FUTURE_STEPS
CURRENT_STEP = NUM_PAST_STEPS
STEP_SECONDS = 0.1  # WOMD's 10 Hz

# Waymo's Track.ObjectType values, as stored in `state/type`.
TYPE_UNSET, TYPE_VEHICLE, TYPE_PEDESTRIAN, TYPE_CYCLIST, TYPE_OTHER = 0, 1, 2, 3, 4
# The agent classes that Waymo's grids render and models predict, by name, vehicles first.
AGENT_TYPES: dict[str, int] = {"vehicles": TYPE_VEHICLE, "pedestrians": TYPE_PEDESTRIAN, "cyclists": TYPE_CYCLIST}


class SceneError(OfmpnetDataError):
    """A scene's content is missing or inconsistent: an undecodable record, a missing or wrongly sized
    feature, no SDC or several, non-finite values or values no real scene holds."""


# What a real scene can hold, checked at valid states, samples and lights only (WOMD pads the rest with -1).
# Waymo's reference checks none of this, so its grids are no guide (ours overflowed their int32 cell index on a
# coordinate of 1e30): these bounds are our choice, far outside every WOMD value and inside what float32 and
# int32 grid math keep exact. WOMD's frame is about 10 km wide (the shared records reach 7,887 m), headings
# are radians written unwrapped (they reach 7.83 rad), vehicles are under 25 m long and at most ~70 m/s fast.
MAX_ABS_POSITION_M = 1e6  # an 80 m grid at 3.2 px/m: 3.2e6 cells from the SDC, within int32 and float32's 0.06 m
MAX_SIZE_M = 1e3  # length, width, height: a box 1 km long covers the whole grid
MAX_ABS_SPEED_M_S = 1e3  # velocity_x, velocity_y: 8 s at this speed is 8 km, 25,600 cells
MAX_ABS_ANGLE_RAD = 1e3  # bbox_yaw, vel_yaw: an angle this size keeps float32's 6e-5 rad
_AGENT_BOUNDS: tuple[tuple[str, float, float], ...] = (
    *((name, -MAX_ABS_POSITION_M, MAX_ABS_POSITION_M) for name in ("x", "y", "z")),
    *((name, 0.0, MAX_SIZE_M) for name in ("length", "width", "height")),
    *((name, -MAX_ABS_SPEED_M_S, MAX_ABS_SPEED_M_S) for name in ("velocity_x", "velocity_y")),
    *((name, -MAX_ABS_ANGLE_RAD, MAX_ABS_ANGLE_RAD) for name in ("bbox_yaw", "vel_yaw")),
)


@dataclasses.dataclass
class Scene:
    """Agents, roadgraph and traffic lights of one scenario.

    Agent arrays are [A, 91] (A agent slots; the motion tf.Example has 128), roadgraph arrays [P, ...]
    (20000 samples in the tf.Example), traffic-light arrays [91, L] (16 lights in the tf.Example).
    Padding slots are marked invalid.
    """

    scenario_id: str
    # Agents, [A, NUM_STEPS].
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    bbox_yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    velocity_x: np.ndarray
    velocity_y: np.ndarray
    vel_yaw: np.ndarray
    timestamp_micros: np.ndarray  # int64
    valid: np.ndarray  # bool
    # Agents, [A].
    agent_type: np.ndarray  # int64, Track.ObjectType
    agent_id: np.ndarray  # int64, -1 for padding
    is_sdc: np.ndarray  # bool
    tracks_to_predict: np.ndarray  # bool
    # Roadgraph samples, [P, 3] or [P].
    roadgraph_xyz: np.ndarray
    roadgraph_dir: np.ndarray
    roadgraph_type: np.ndarray  # int64
    roadgraph_id: np.ndarray  # int64
    roadgraph_valid: np.ndarray  # bool
    # Traffic lights, [NUM_STEPS, L].
    traffic_light_state: np.ndarray  # int64, TrafficSignalLaneState.State
    traffic_light_valid: np.ndarray  # bool
    traffic_light_x: np.ndarray
    traffic_light_y: np.ndarray
    traffic_light_z: np.ndarray
    traffic_light_id: np.ndarray  # int64, the controlled lane's id
    # Per-agent extras of the motion format that round-trip through the writer.
    objects_of_interest: np.ndarray | None = None  # int64 [A]
    difficulty_level: np.ndarray | None = None  # int64 [A]
    traffic_light_timestamp_micros: np.ndarray | None = None  # int64 [NUM_STEPS], -1 where no light state

    AGENT_STEP_FIELDS: ClassVar[tuple[str, ...]] = (
        "x", "y", "z", "bbox_yaw", "length", "width", "height",
        "velocity_x", "velocity_y", "vel_yaw", "timestamp_micros", "valid",
    )
    AGENT_FIELDS: ClassVar[tuple[str, ...]] = ("agent_type", "agent_id", "is_sdc", "tracks_to_predict")
    TRAFFIC_LIGHT_FIELDS: ClassVar[tuple[str, ...]] = (
        "traffic_light_state", "traffic_light_valid", "traffic_light_x", "traffic_light_y",
        "traffic_light_z", "traffic_light_id",
    )

    @property
    def num_agents(self) -> int:
        return int(self.x.shape[0])

    @property
    def sdc_index(self) -> int:
        """Slot of the self-driving car; a scene must have exactly one."""
        slots = np.flatnonzero(self.is_sdc)
        if len(slots) != 1:
            raise SceneError(f"scene {self.scenario_id!r}: expected exactly one SDC, found {len(slots)}")
        return int(slots[0])

    def validate(self) -> Scene:
        """Checks shapes, the single SDC and its current state, and that every valid state, roadgraph sample and
        light holds finite values within what a real scene can (MAX_ABS_POSITION_M and the bounds beside it);
        returns self so readers can chain it."""
        num_agents = self.num_agents
        for name in self.AGENT_STEP_FIELDS:
            _expect_shape(self, name, (num_agents, NUM_STEPS))
        for name in self.AGENT_FIELDS:
            _expect_shape(self, name, (num_agents,))
        num_points = self.roadgraph_xyz.shape[0]
        _expect_shape(self, "roadgraph_xyz", (num_points, 3))
        _expect_shape(self, "roadgraph_dir", (num_points, 3))
        for name in ("roadgraph_type", "roadgraph_id", "roadgraph_valid"):
            _expect_shape(self, name, (num_points,))
        num_lights = self.traffic_light_state.shape[-1] if self.traffic_light_state.ndim == 2 else -1
        for name in self.TRAFFIC_LIGHT_FIELDS:
            _expect_shape(self, name, (NUM_STEPS, num_lights))
        for name, shape in (
            ("objects_of_interest", (num_agents,)),
            ("difficulty_level", (num_agents,)),
            ("traffic_light_timestamp_micros", (NUM_STEPS,)),
        ):
            if getattr(self, name) is not None:
                _expect_shape(self, name, shape)
        sdc = self.sdc_index
        if not self.valid[sdc, CURRENT_STEP]:
            raise SceneError(f"scene {self.scenario_id!r}: the SDC (slot {sdc}) is not valid at the current step")
        current = [self.x[sdc, CURRENT_STEP], self.y[sdc, CURRENT_STEP], self.bbox_yaw[sdc, CURRENT_STEP]]
        if not np.all(np.isfinite(current)):
            raise SceneError(f"scene {self.scenario_id!r}: the SDC's current x, y or bbox_yaw is not finite")

        def agent(at: tuple[int, ...]) -> str:
            return f"agent {int(self.agent_id[at[0]])} (slot {at[0]}) at step {at[1]}"

        def sample(at: tuple[int, ...]) -> str:
            return f"roadgraph sample {at[0]}"

        def light(at: tuple[int, ...]) -> str:
            return f"traffic light {at[1]} at step {at[0]}"

        for name, low, high in _AGENT_BOUNDS:
            _expect_within(self, name, self.valid, low, high, agent)
        _expect_within(self, "roadgraph_xyz", self.roadgraph_valid, -MAX_ABS_POSITION_M, MAX_ABS_POSITION_M, sample)
        _expect_within(self, "roadgraph_dir", self.roadgraph_valid, -np.inf, np.inf, sample)  # read by no grid
        for name in ("traffic_light_x", "traffic_light_y", "traffic_light_z"):
            _expect_within(self, name, self.traffic_light_valid, -MAX_ABS_POSITION_M, MAX_ABS_POSITION_M, light)
        return self


def _expect_within(scene: Scene, name: str, valid: np.ndarray, low: float, high: float,
                   place: Callable[[tuple[int, ...]], str]) -> None:
    """Raises a SceneError naming the field and `place` (the agent, sample or light) of the first valid value
    that is not finite or lies outside [low, high]."""
    values = getattr(scene, name)
    within = (np.isfinite(values) & (values >= low) & (values <= high)).reshape(valid.shape + (-1,)).all(axis=-1)
    bad = np.argwhere(valid & ~within)
    if not len(bad):
        return
    where = tuple(int(i) for i in bad[0])
    value = np.ravel(values[where])
    problem = "is not finite" if not np.all(np.isfinite(value)) else f"lies outside [{low:g}, {high:g}]"
    shown = ", ".join(f"{v:.7g}" for v in value)
    raise SceneError(f"scene {scene.scenario_id!r}: field {name!r} of {place(where)} {problem}: {shown}")


def _expect_shape(scene: Scene, name: str, shape: tuple[int, ...]) -> None:
    actual = getattr(scene, name).shape
    if actual != shape:
        raise SceneError(f"scene {scene.scenario_id!r}: field {name!r} has shape {actual}, expected {shape}")
