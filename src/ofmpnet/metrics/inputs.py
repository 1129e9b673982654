"""The metrics' inputs as the kernel takes them: ground truth and predictions checked against the task, as
contiguous float32 tensors on one device, with errors that name the array."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch

from ofmpnet.errors import MetricsError
from ofmpnet.grids import waypoint_key
from ofmpnet.task import TaskConfig

# Named grids, numpy arrays or torch tensors (not `ofmpnet.grids.Grids`, the builder's output).
GridMapping = Mapping[str, "np.ndarray | torch.Tensor"]
# Channels of each input; the truth also holds the flow-origin occupancy that the predicted flow warps.
PRED_KEYS = {"observed_occupancy": 1, "occluded_occupancy": 1, "flow": 2}
TRUE_KEYS = {**PRED_KEYS, "flow_origin_occupancy": 1}


def device_of(*grids: GridMapping) -> torch.device:
    """The device of the first torch tensor among the inputs; CPU when all are numpy."""
    for mapping in grids:
        if isinstance(mapping, Mapping):
            for value in mapping.values():
                if isinstance(value, torch.Tensor):
                    return value.device
    return torch.device("cpu")


def as_grids(
    grids: GridMapping, keys: dict[str, int], config: TaskConfig, role: str, device: torch.device,
    check_probabilities: bool = True,
) -> dict[str, torch.Tensor]:
    """Contiguous float32 tensors [B,K,H,W,C] on `device`, checked against the config (and occupancy in [0, 1]
    with `check_probabilities`); errors name the key."""
    if not isinstance(grids, Mapping):
        raise MetricsError(f"{role} must be a mapping with keys {sorted(keys)}, got {type(grids).__name__}"
                           f"{_grids_hint(grids, keys)}")
    out = {}
    for key, channels in keys.items():
        if key not in grids:
            raise MetricsError(f"{role}[{key!r}] is missing (need {sorted(keys)}){_grids_hint(grids, keys)}")
        dtype = getattr(grids[key], "dtype", None)
        if dtype is not None and (torch.is_complex(grids[key]) if isinstance(dtype, torch.dtype)
                                  else np.dtype(dtype).kind not in "biuf"):
            raise MetricsError(f"{role}[{key!r}] holds {dtype} values; occupancy and flow are real numbers")
        try:
            value = torch.as_tensor(grids[key], dtype=torch.float32, device=device)
        except (TypeError, ValueError, RuntimeError) as error:
            raise MetricsError(f"{role}[{key!r}] is not a numeric array: {error}") from error
        expected = (config.num_waypoints, config.grid_height_cells, config.grid_width_cells, channels)
        if tuple(value.shape[-4:]) != expected or value.dim() not in (4, 5):
            raise MetricsError(
                f"{role}[{key!r}] has shape {tuple(value.shape)}, expected [B,] {expected} for this config")
        value = value.reshape(-1, *expected).contiguous()
        # Flow is also read as one int64 per cell, which needs 8-byte alignment.
        out[key] = value.clone() if channels == 2 and value.storage_offset() % 2 else value
        if channels == 1 and check_probabilities:
            _check_probabilities(value, role, key)
    batches = {value.shape[0] for value in out.values()}
    if len(batches) > 1:
        raise MetricsError(f"{role} arrays disagree on the batch size: {sorted(batches)}")
    return out


def _grids_hint(grids: object, keys: dict[str, int]) -> str:
    """The way from `build_grids` output, when that is what came in."""
    try:
        from_build_grids = any(waypoint_key(key) in grids for key in keys)
    except TypeError:
        return ""
    return ": these are build_grids' keys, pass metrics.truth_from_grids(grids)" if from_build_grids else ""


def _check_probabilities(occupancy: torch.Tensor, role: str, key: str) -> None:
    """Raises when an occupancy grid holds values outside [0, 1] (NaN and inf are `check_finite`'s to name)."""
    if occupancy.numel() == 0:
        return
    low, high = torch.aminmax(occupancy)
    if not (torch.isfinite(low) and torch.isfinite(high)):
        return
    if low < 0 or high > 1:
        what = ("these look like logits: apply a sigmoid first (inference.to_predictions does)" if role == "pred"
                else "occupancy is 0 or 1")
        raise MetricsError(f"{role}[{key!r}] holds values in [{low.item():.4g}, {high.item():.4g}], outside [0, 1]: "
                           f"{what}")


def check_epe(epe_sums: torch.Tensor, flow: torch.Tensor) -> None:
    """Raises when finite but huge predicted flows overflow the float32 end-point errors (Waymo's reference
    would report an infinite EPE), rather than return an infinite metric."""
    if not bool(torch.isfinite(epe_sums).all()):
        raise MetricsError(f"pred['flow'] holds flows up to {flow.abs().max().item():.3g} cells, so large that "
                           f"their end-point error overflows float32 (the grid is {flow.shape[-2]} cells wide)")


def check_finite(total: torch.Tensor, true: dict[str, torch.Tensor], pred: dict[str, torch.Tensor]) -> None:
    """Raises naming the first input with NaN or inf when `total`, a sum over all of them, is not finite.

    Finite values can overflow a sum too (huge flows), so a non-finite sum alone is no error.
    """
    if math.isfinite(total.item()):
        return
    for role, arrays in (("true", true), ("pred", pred)):
        for key, array in arrays.items():
            if not bool(torch.isfinite(array).all()):
                raise MetricsError(f"{role}[{key!r}] holds NaN or infinite values")
