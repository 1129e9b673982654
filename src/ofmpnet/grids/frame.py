"""The frame of the grids: a batch of scenes stacked and padded (`SceneBatch`), and each scene's
SDC-centred, heading-up frame mapped to grid cells (`SdcFrame`), as Waymo's reference transforms points."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from ofmpnet.data.scene import CURRENT_STEP, Scene
from ofmpnet.reference_math import HALF_PI_FLOAT32, libm_sincos
from ofmpnet.task import TaskConfig


@dataclasses.dataclass
class SceneBatch:
    """The scene fields the grids need, stacked over a batch and padded to the largest scene."""

    x: torch.Tensor  # [B, A, T] float32
    y: torch.Tensor
    bbox_yaw: torch.Tensor
    length: torch.Tensor
    width: torch.Tensor
    valid: torch.Tensor  # [B, A, T] bool
    agent_type: torch.Tensor  # [B, A] int64
    sdc_x: torch.Tensor  # [B] float32, the SDC's current pose
    sdc_y: torch.Tensor
    sdc_yaw: torch.Tensor
    roadgraph_x: torch.Tensor  # [B, P] float32
    roadgraph_y: torch.Tensor
    roadgraph_valid: torch.Tensor  # [B, P] bool

    @property
    def batch_size(self) -> int:
        return int(self.x.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[2])

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene], device: torch.device | str | None = None) -> SceneBatch:
        if not scenes:
            raise ValueError("build_grids needs at least one scene")
        sdc = [scene.sdc_index for scene in scenes]
        fields = {
            name: stack_padded([getattr(scene, name) for scene in scenes], 0, device, np.float32)
            for name in ("x", "y", "bbox_yaw", "length", "width")
        }
        return cls(
            **fields,
            valid=stack_padded([scene.valid for scene in scenes], 0, device, np.bool_),
            agent_type=stack_padded([scene.agent_type for scene in scenes], 0, device, np.int64),
            sdc_x=_float32([scene.x[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            sdc_y=_float32([scene.y[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            sdc_yaw=_float32([scene.bbox_yaw[i, CURRENT_STEP] for scene, i in zip(scenes, sdc)], device),
            roadgraph_x=stack_padded([scene.roadgraph_xyz[:, 0] for scene in scenes], 0, device, np.float32),
            roadgraph_y=stack_padded([scene.roadgraph_xyz[:, 1] for scene in scenes], 0, device, np.float32),
            roadgraph_valid=stack_padded([scene.roadgraph_valid for scene in scenes], 0, device, np.bool_),
        )


def stack_padded(
    arrays: Sequence[np.ndarray], fill: float | int | bool, device: torch.device | str | None = None,
    dtype: type | None = None,
) -> torch.Tensor:
    """[B, max length, ...] tensor of per-scene arrays (of `dtype`, default the first's), padded with `fill`."""
    length = max(len(array) for array in arrays)
    out = np.full((len(arrays), length) + arrays[0].shape[1:], fill, dtype=dtype or arrays[0].dtype)
    for i, array in enumerate(arrays):
        out[i, : len(array)] = array
    return torch.from_numpy(out).to(device)


def _float32(values: Sequence[float] | np.ndarray, device: torch.device | str | None) -> torch.Tensor:
    return torch.from_numpy(np.asarray(values, dtype=np.float32)).to(device)


class SdcFrame:
    """The SDC-centred, SDC-heading-up frame of each scene, and its mapping to grid cells."""

    def __init__(self, batch: SceneBatch, config: TaskConfig) -> None:
        self.batch = batch
        self.config = config
        self.ppm = torch.tensor(config.pixels_per_meter, dtype=torch.float32, device=batch.x.device)
        if config.normalize_sdc_yaw:
            angle = HALF_PI_FLOAT32 - batch.sdc_yaw.cpu().numpy()
            # One angle per scene: the reference evaluates it on TF's scalar path (libm).
            sine, cosine = libm_sincos(angle)
            self.angle = _float32(angle, batch.x.device)
            self.sin = _float32(sine, batch.x.device)
            self.cos = _float32(cosine, batch.x.device)

    def to_frame(self, x: torch.Tensor, y: torch.Tensor, scene: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World (x, y) of points in scenes `scene` (same shape) -> SDC frame, in meters."""
        x = x - self.batch.sdc_x[scene]
        y = y - self.batch.sdc_y[scene]
        if self.config.normalize_sdc_yaw:
            cos, sin = self.cos[scene], self.sin[scene]
            x, y = cos * x - sin * y, sin * x + cos * y
        return x, y

    def to_cells(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """SDC-frame meters -> (column, row) offsets from the SDC's cell, as float32 whole numbers, and
        each point's int32 cell relative to the SDC's cell in a plane with a one-cell apron, where
        off-grid points land (add `apron_origin` for the index in the plane).

        The reference's cell is round(x * ppm) + sdc_x_in_grid; keeping the offset apart changes no
        value below 2**24 cells (5000 km), and clamping into the apron replaces four comparisons.
        """
        config = self.config
        col = torch.mul(x, self.ppm).round_()
        row = torch.mul(y, -self.ppm).round_()
        cell = col.clamp(-config.sdc_x_in_grid - 1, config.grid_width_cells - config.sdc_x_in_grid)
        row_in_apron = row.clamp(-config.sdc_y_in_grid - 1, config.grid_height_cells - config.sdc_y_in_grid)
        # Whole numbers below 2**24, so exact in float32, fused or not.
        cell = cell.add_(row_in_apron, alpha=self.apron_width).to(torch.int32)
        return col, row, cell

    @property
    def apron_width(self) -> int:
        return self.config.grid_width_cells + 2

    @property
    def apron_origin(self) -> int:
        """Index of the SDC's cell in an apron plane."""
        return (self.config.sdc_y_in_grid + 1) * self.apron_width + self.config.sdc_x_in_grid + 1
