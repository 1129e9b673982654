"""`Scene`: one WOMD scenario in memory, the single type every reader returns and every consumer takes.

Arrays follow the motion tf.Example layout (agent slots x 91 steps, 10 past + current + 80 future), so
a Scene read from either record format feeds the grids, features and writers the same way.
"""

from __future__ import annotations

import dataclasses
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


class SceneError(OfmpnetDataError):
    """A scene's content is missing or inconsistent: an undecodable record, a missing or wrongly sized
    feature, no SDC or several, non-finite values."""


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
        """Checks shapes, the single SDC and the SDC's current state; returns self so readers can chain it."""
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
        for name in ("x", "y", "bbox_yaw", "length", "width"):
            values = getattr(self, name)
            if not np.all(np.isfinite(values[self.valid])):
                raise SceneError(f"scene {self.scenario_id!r}: field {name!r} is not finite at a valid state")
        return self


def _expect_shape(scene: Scene, name: str, shape: tuple[int, ...]) -> None:
    actual = getattr(scene, name).shape
    if actual != shape:
        raise SceneError(f"scene {scene.scenario_id!r}: field {name!r} has shape {actual}, expected {shape}")
