"""Ground-truth occupancy and flow grids, cell for cell as Waymo's reference renders them.

Mirrors `waymo_open_dataset.utils.occupancy_flow_{renderer,grids}` without TensorFlow, vectorised in
torch over a batch of scenes, on any device. The reference's subtle points, all reproduced here:

- float32 throughout, each multiply and add rounded on its own (no fused ops), in the reference's order;
- the scene is translated to the SDC's current position and, with `normalize_sdc_yaw`, rotated by
  float32(pi/2) - yaw so the SDC heads up, with TF's own sine and cosine (`reference_math`);
- each box is sampled on a `agent_points_per_side_length` x `agent_points_per_side_width` lattice;
  points go to cells by `round` (half to even) of meters x pixels_per_meter;
- "currently observed" means valid at any past or current step; occluded agents are the others;
- flow is backward: (earlier - later) position in whole cells, placed at the later position, where both
  states are valid, averaged per cell over the points that land there;
- cumulative waypoints take the max occupancy over the interval and, per flow channel, the mean of
  the non-zero values.

Only what is asked for is computed: the agent states of the steps that the requested keys need are
sampled once and shared by every grid.

The modules: `frame` (the stacked batch and each scene's SDC frame), `render` (agent sample points into
occupancy and flow; the roadgraph and trails) and this one (the keys, `build_grids` and its plan).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import torch

from ofmpnet.data.scene import AGENT_TYPES, Scene
from ofmpnet.errors import ConfigError
from ofmpnet.grids.frame import SceneBatch, SdcFrame, stack_padded
from ofmpnet.grids.render import TYPE_CODES, Renderer, agent_trails, render_roadgraph, sample_agent_points
from ofmpnet.task import TaskConfig

__all__ = [
    "ALL_KEYS", "EXTRA_KEYS", "KNOWN_KEYS", "TIMESTEP_FIELDS", "TRAINING_KEYS", "VIS_KEYS", "WAYPOINT_FIELDS", "Grids",
    "SceneBatch", "SdcFrame", "build_grids", "stack_padded", "waypoint_key",
]

TIMESTEP_FIELDS = (
    "current_occupancy",
    "past_occupancy",
    "future_observed_occupancy",
    "future_occluded_occupancy",
    "all_flow",
    "all_occupancy",
)
WAYPOINT_FIELDS = ("observed_occupancy", "occluded_occupancy", "flow", "flow_origin_occupancy")
VIS_KEYS = ("vis/roadgraph", "vis/agent_trails")


def waypoint_key(field: str, agents: str = "vehicles") -> str:
    """The key of a waypoint grid: `waypoint/<agents>/<field>`, e.g. waypoint/vehicles/flow."""
    return f"waypoint/{agents}/{field}"



ALL_KEYS: tuple[str, ...] = (
    tuple(f"timestep/{name}/{field}" for name in AGENT_TYPES for field in TIMESTEP_FIELDS)
    + tuple(waypoint_key(field, name) for name in AGENT_TYPES for field in WAYPOINT_FIELDS)
    + VIS_KEYS
)
# Beyond Waymo's keys: the backward flow into the current step, which model inputs use (the reference has
# it only inside `all_flow`, whose 81 steps cost far more to render).
EXTRA_KEYS: tuple[str, ...] = tuple(f"timestep/{name}/current_flow" for name in AGENT_TYPES)
KNOWN_KEYS = ALL_KEYS + EXTRA_KEYS
# What a training sample needs: the 11 input steps of every type, the map, and the vehicle targets.
TRAINING_KEYS: tuple[str, ...] = (
    tuple(f"timestep/{name}/{field}" for name in AGENT_TYPES for field in ("past_occupancy", "current_occupancy"))
    + ("vis/roadgraph",)
    + tuple(waypoint_key(field) for field in WAYPOINT_FIELDS)
)


class Grids:
    """Grids of a batch of scenes, keyed and laid out like Waymo's: `grids[key]` is [B, ...golden shape].

    Occupancy grids (and the roadgraph) are bool tensors, a quarter of float32's memory and traffic; flows
    and agent trails are float32. `to_numpy` returns float32 throughout, as the reference does. Tensors
    may be views into shared renders: copy one before writing into it.
    """

    def __init__(self, tensors: dict[str, torch.Tensor], scenario_ids: list[str]) -> None:
        self.tensors = tensors
        self.scenario_ids = scenario_ids

    def __getitem__(self, key: str) -> torch.Tensor:
        return self.tensors[key]

    def __contains__(self, key: str) -> bool:
        return key in self.tensors

    def keys(self) -> list[str]:
        return list(self.tensors)

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def to_numpy(self, i: int = 0) -> dict[str, np.ndarray]:
        """float32 arrays of scene i, keyed and shaped exactly like the golden `*_grids.npz` files."""
        return {key: value[i].to(torch.float32).contiguous().cpu().numpy() for key, value in self.tensors.items()}


def build_grids(
    scenes: Scene | Sequence[Scene],
    config: TaskConfig | None = None,
    keys: Iterable[str] | None = None,
    device: torch.device | str | None = None,
) -> Grids:
    """Renders the requested grids (default: Waymo's, `ALL_KEYS`; any of `KNOWN_KEYS`) for one scene or a batch."""
    config = config or TaskConfig()
    scene_list = [scenes] if isinstance(scenes, Scene) else list(scenes)
    requested = list(ALL_KEYS if keys is None else dict.fromkeys(keys))
    unknown = [key for key in requested if key not in KNOWN_KEYS]
    if unknown:
        raise ConfigError(f"unknown grid key(s) {unknown}; known keys are ofmpnet.grids.KNOWN_KEYS")
    batch = SceneBatch.from_scenes(scene_list, device)
    expected_steps = config.num_past_steps + 1 + config.num_future_steps
    if batch.num_steps != expected_steps:
        raise ConfigError(f"scenes have {batch.num_steps} steps, the config needs {expected_steps}")
    if config.waypoint_size > config.num_past_steps + 1:
        raise ConfigError(
            f"waypoint size {config.waypoint_size} exceeds the {config.num_past_steps + 1} history steps, "
            "so the first waypoint has no flow origin (Waymo's reference refuses this config too)"
        )
    plan = _Plan(config, requested)
    frame = SdcFrame(batch, config)
    renderer = Renderer(frame, sample_agent_points(frame, plan.wanted.to(batch.x.device)))
    tensors = plan.assemble(renderer, frame)
    return Grids({key: tensors[key] for key in requested}, [scene.scenario_id for scene in scene_list])


class _Plan:
    """Which steps and types the requested keys need, and how to cut the keys out of two shared renders:
    one of occupancy (observed and occluded agents apart), one of flow."""

    def __init__(self, config: TaskConfig, keys: list[str]) -> None:
        self.config = config
        self.keys = keys
        current = config.num_past_steps
        total = config.num_past_steps + 1 + config.num_future_steps
        size = config.waypoint_size
        ends = [current + (k + 1) * size for k in range(config.num_waypoints)]
        cumulative = config.cumulative_waypoints
        # The steps each field reads, with the agents it counts.
        self.sources: dict[str, tuple[str, list[int]]] = {
            "current_occupancy": ("all", [current]),
            "past_occupancy": ("all", list(range(current))),
            "future_observed_occupancy": ("observed", list(range(current + 1, total))),
            "future_occluded_occupancy": ("occluded", list(range(current + 1, total))),
            "all_occupancy": ("all", list(range(total))),
            "all_flow": ("flow", list(range(size, total))),
            "current_flow": ("flow", [current]),
            "observed_occupancy": ("observed", list(range(current + 1, total)) if cumulative else ends),
            "occluded_occupancy": ("occluded", list(range(current + 1, total)) if cumulative else ends),
            "flow": ("flow", list(range(current + 1, total)) if cumulative else ends),
            "flow_origin_occupancy": (
                "all", list(range(current + 1 - size, total - size)) if cumulative else [e - size for e in ends]
            ),
        }
        wanted_fields = [(key.split("/")[1], key.split("/")[2]) for key in keys if not key.startswith("vis/")]
        if "vis/agent_trails" in keys:
            wanted_fields += [
                (name, field) for name in AGENT_TYPES for field in ("past_occupancy", "current_occupancy")
            ]
        self.wanted = torch.zeros((total, len(TYPE_CODES)), dtype=torch.bool)
        occupancy_steps: set[int] = set()
        flow_steps: set[int] = set()
        occupancy_types: set[int] = set()
        flow_types: set[int] = set()
        for name, field in wanted_fields:
            agents, steps = self.sources[field]
            slot = list(AGENT_TYPES).index(name)
            self.wanted[steps, slot] = True
            if agents == "flow":
                self.wanted[[step - size for step in steps], slot] = True
                flow_steps.update(steps)
                flow_types.add(slot)
            else:
                occupancy_steps.update(steps)
                occupancy_types.add(slot)
        self.occupancy_steps, self.occupancy_types = sorted(occupancy_steps), sorted(occupancy_types)
        self.flow_steps, self.flow_types = sorted(flow_steps), sorted(flow_types)

    @staticmethod
    def _positions(steps: list[int], rendered: list[int]) -> slice | torch.Tensor:
        """Where `steps` sit among the `rendered` steps: a slice when contiguous, so a view is taken."""
        positions = [rendered.index(step) for step in steps]
        if positions == list(range(positions[0], positions[0] + len(positions))):
            return slice(positions[0], positions[0] + len(positions))
        return torch.tensor(positions)

    def _segments(self, planes: torch.Tensor, reduce: str) -> torch.Tensor:
        """[B, waypoint steps, H, W(, 2)] -> [B, K, H, W(, 2)]: per waypoint, over its interval."""
        if not self.config.cumulative_waypoints:
            return planes
        k, size = self.config.num_waypoints, self.config.waypoint_size
        segments = planes.reshape(planes.shape[:1] + (k, size) + planes.shape[2:])
        if reduce == "any":
            return segments.any(dim=2)
        # Per flow channel, the mean of the non-zero values, summed in step order as TF does.
        total = segments[:, :, 0]
        for i in range(1, size):
            total = total + segments[:, :, i]
        nonzero = (segments != 0).sum(dim=2).to(torch.float32)
        return torch.where(nonzero > 0, total / nonzero.clamp(min=1), 0.0)

    def assemble(self, renderer: Renderer, frame: SdcFrame) -> dict[str, torch.Tensor]:
        """Renders once, then slices, reduces and lays out the requested keys."""
        occupancy = renderer.occupancy(self.occupancy_steps, self.occupancy_types) if self.occupancy_steps else None
        flow = renderer.flow(self.flow_steps, self.flow_types) if self.flow_steps else None
        cache: dict[tuple[str, tuple[int, ...]], torch.Tensor] = {}

        def source(field: str) -> torch.Tensor:
            """[B, types, steps, H, W(, 2)] that `field` reads."""
            agents, steps = self.sources[field]
            if (agents, tuple(steps)) not in cache:
                if agents == "flow":
                    planes = flow[:, :, self._positions(steps, self.flow_steps)]
                else:
                    planes = occupancy[:, :, :, self._positions(steps, self.occupancy_steps)]
                    if agents == "all":  # OR before cropping, while the planes are contiguous
                        planes = planes[:, :, 0] | planes[:, :, 1]
                    else:
                        planes = planes[:, :, 0 if agents == "observed" else 1]
                    planes = renderer.crop(planes)
                cache[agents, tuple(steps)] = planes
            return cache[agents, tuple(steps)]

        out: dict[str, torch.Tensor] = {}
        for key in self.keys:
            if key.startswith("vis/"):
                continue
            group, name, field = key.split("/")
            slot = list(AGENT_TYPES).index(name)
            types = self.flow_types if self.sources[field][0] == "flow" else self.occupancy_types
            planes = source(field)[:, types.index(slot)]
            if group == "timestep":
                # [B, steps, H, W(, 2)] -> [B, H, W, steps(, 2)]
                out[key] = planes.movedim(1, 3)
            elif field == "flow":
                out[key] = self._segments(planes, "mean")
            else:
                out[key] = self._segments(planes, "any")[..., None]
        if "vis/roadgraph" in self.keys:
            out["vis/roadgraph"] = render_roadgraph(frame)
        if "vis/agent_trails" in self.keys:
            history = torch.cat((source("past_occupancy"), source("current_occupancy")), dim=2)
            out["vis/agent_trails"] = agent_trails(history)
        return out
