"""Model inputs: the one contract between the data (Scenes and grids) and every model in the zoo.

`ModelInputs` is what a model's `forward` takes; `FeatureConfig` fixes its sizes. The builder that makes
ModelInputs from Scenes lives here too (`build_inputs`).
"""

from __future__ import annotations

import dataclasses

import torch

from ofmpnet.config import TaskConfig

# Channels of `ModelInputs.road_map`, in order.
ROAD_MAP_CHANNELS = (
    "lane_center",
    "road_line",
    "road_edge",
    "crosswalk",
    "stop_sign",
    "light_stop",  # current traffic-light state at its stop point: stop / caution / go / unknown
    "light_caution",
    "light_go",
    "light_unknown",
)
# Per-step features of `ModelInputs.agents`, in order, in the SDC frame.
AGENT_FEATURES = ("x", "y", "velocity_x", "velocity_y", "yaw")
AGENT_TYPE_CHANNELS = ("vehicle", "pedestrian", "cyclist")
# Channels of `ModelInputs.history_occupancy`.
HISTORY_OCCUPANCY_CHANNELS = ("vehicles", "pedestrians_and_cyclists")
# Output of every model: [B, K, OUTPUT_CHANNELS, H, W].
OUTPUT_CHANNELS = ("observed_occupancy_logit", "occluded_occupancy_logit", "flow_dx", "flow_dy")


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """Sizes of the model inputs. The output grid is the task's; the history input grid, centred on the
    same SDC frame at the same resolution, may be wider so that agents about to enter are seen."""

    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    input_height_cells: int = 512
    input_width_cells: int = 512
    num_observed_agents: int = 48
    num_approaching_agents: int = 16

    @property
    def num_agents(self) -> int:
        return self.num_observed_agents + self.num_approaching_agents

    @property
    def num_history_steps(self) -> int:
        return self.task.num_past_steps + 1


@dataclasses.dataclass
class ModelInputs:
    """A batch of model inputs (all float32 unless noted), B scenes.

    - history_occupancy [B, 2, T, Hin, Win]: occupancy of HISTORY_OCCUPANCY_CHANNELS at the T = 11 history
      steps, on the input grid;
    - history_flow [B, 2, Hin, Win]: backward flow (dx, dy, grid cells) of vehicles from 1 s ago to now;
    - road_map [B, len(ROAD_MAP_CHANNELS), H, W]: the map raster on the output grid;
    - agents [B, N, T, len(AGENT_FEATURES)]: trajectories, normalised; N = observed + approaching agents;
    - agent_types [B, N, len(AGENT_TYPE_CHANNELS)]: one-hot;
    - agent_valid [B, N, T] bool: which states exist (padding agents are all False).
    """

    history_occupancy: torch.Tensor
    history_flow: torch.Tensor
    road_map: torch.Tensor
    agents: torch.Tensor
    agent_types: torch.Tensor
    agent_valid: torch.Tensor

    def to(self, device: torch.device | str, non_blocking: bool = False) -> ModelInputs:
        return ModelInputs(**{
            field.name: getattr(self, field.name).to(device, non_blocking=non_blocking)
            for field in dataclasses.fields(self)
        })

    @property
    def batch_size(self) -> int:
        return int(self.history_occupancy.shape[0])

    @classmethod
    def random(cls, config: FeatureConfig, batch_size: int, generator: torch.Generator | None = None) -> ModelInputs:
        """A valid random batch (sparse occupancy, a few valid agents), for tests, benchmarks and export."""
        t, n = config.num_history_steps, config.num_agents
        h_in, w_in = config.input_height_cells, config.input_width_cells
        h, w = config.task.grid_height_cells, config.task.grid_width_cells

        def rand(*shape: int) -> torch.Tensor:
            return torch.rand(shape, generator=generator)

        valid = rand(batch_size, n, 1) < 0.5
        types = torch.nn.functional.one_hot(
            torch.randint(0, len(AGENT_TYPE_CHANNELS), (batch_size, n), generator=generator), len(AGENT_TYPE_CHANNELS)
        ).float()
        return cls(
            history_occupancy=(rand(batch_size, len(HISTORY_OCCUPANCY_CHANNELS), t, h_in, w_in) < 0.05).float(),
            history_flow=torch.randn((batch_size, 2, h_in, w_in), generator=generator) * (rand(batch_size, 1, h_in, w_in) < 0.05),
            road_map=(rand(batch_size, len(ROAD_MAP_CHANNELS), h, w) < 0.05).float(),
            agents=torch.randn((batch_size, n, t, len(AGENT_FEATURES)), generator=generator),
            agent_types=types,
            agent_valid=valid.expand(batch_size, n, t).clone(),
        )
