"""What a sensor on the SDC sees: agents within range and not hidden behind vehicles or buildings.

Each occluder (a vehicle box or a building footprint) covers, from the viewer, a cone: the directions
within its widest corner angle of its centre direction. Buildings, and vehicles taller than the sensor,
hide everything in their cone beyond them. A lower vehicle casts a shadow of limited length: a point at
height h behind an occluder of height H < SENSOR_HEIGHT stays hidden while the sensor's line of sight
to h - MARGIN passes below the occluder's top, i.e. up to distance d * (S + M - h) / (S - H) for an
occluder at distance d. (For speed only the farthest occluder nearer than the point, in whose cone the
point lies, is checked; it has the longest shadow unless heights differ.) An agent is seen when any of
three points along its length (rear, centre, front) is not hidden. Like a tracker, short gaps (up to
half a second) in a track are bridged.
"""

from __future__ import annotations

import dataclasses

import numpy as np

_POINTS = (-0.4, 0.0, 0.4)  # along the length, as fractions of it
_GAP_STEPS = 5
SENSOR_HEIGHT = 2.3  # metres, a roof-mounted lidar
MARGIN = 0.15  # metres of an agent's top that must be in sight


def _compact(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the column indices where `mask` holds, left-aligned in [T, K] (K the largest count),
    and which of those slots are real."""
    counts = mask.sum(1)
    width = max(int(counts.max()) if len(counts) else 0, 1)
    index = np.argsort(~mask, axis=1, kind="stable")[:, :width]
    return index, np.arange(width)[None, :] < counts[:, None]


def _cones(cx: np.ndarray, cy: np.ndarray, corners_x: np.ndarray, corners_y: np.ndarray) -> tuple[np.ndarray, ...]:
    """Unit direction to each centre and the cosine of each cone's half angle; corners [..., 4]."""
    r = np.maximum(np.hypot(cx, cy), 1e-3)
    ux, uy = cx / r, cy / r
    corner_r = np.hypot(corners_x, corners_y)
    cos_half = ((corners_x * ux[..., None] + corners_y * uy[..., None]) / corner_r).min(-1)
    return ux, uy, cos_half, r


def observed(
    viewer: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    height: np.ndarray,
    present: np.ndarray,
    occludes: np.ndarray,
    buildings: np.ndarray,
    sensor_range: float,
    stride: int = 2,
) -> np.ndarray:
    """bool [T, A]: the steps at which a tracker on the viewer has each agent.

    viewer: [T, 2] sensor position; x, y, heading, present: [T, A] agent states; length, width, height,
    occludes: [A] box sizes and which agents block the view (vehicles); buildings: [B, 4, 2] footprints.
    Lines of sight are traced every `stride` steps (and at the last); a step between counts as seen
    where both its neighbours do.
    """
    num_steps = len(x)
    traced = np.unique(np.append(np.arange(0, num_steps, stride), num_steps - 1))
    seen = np.zeros(present.shape, bool)
    seen[traced] = line_of_sight(viewer[traced], x[traced], y[traced], heading[traced], length, width, height,
                                 present[traced], occludes, buildings, sensor_range)
    steps = np.arange(num_steps)
    before = traced[np.searchsorted(traced, steps, side="right") - 1]
    after = traced[np.searchsorted(traced, steps)]
    return bridge_gaps(seen[before] & seen[after]) & present


@dataclasses.dataclass(frozen=True)
class _Boxes:
    """The agents' boxes seen from the viewer at each traced step, float32: centre relative to the viewer
    ([T, A]), heading cosine and sine ([T, A]), length and width ([A])."""

    x: np.ndarray
    y: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    length: np.ndarray
    width: np.ndarray


def _occluders(boxes: _Boxes, height: np.ndarray, blocking: np.ndarray, viewer: np.ndarray,
               buildings: np.ndarray) -> tuple[np.ndarray, ...]:
    """The cones of the `blocking` vehicle boxes (not the viewer), then of the buildings, nearest first
    per step: unit direction (ux, uy), cosine of the half angle, depth, and `drop`, the shadow's fall per
    metre of height (0 for occluders that hide everything behind them); each [T, O]."""
    rows = np.arange(len(boxes.x))[:, None]
    blockers, real = _compact(blocking)
    bx, by = boxes.x[rows, blockers], boxes.y[rows, blockers]
    bc, bs = boxes.cos[rows, blockers], boxes.sin[rows, blockers]
    half_l, half_w = boxes.length[blockers] / 2, boxes.width[blockers] / 2
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float32)
    corners_x = bx[..., None] + signs[:, 0] * (bc * half_l)[..., None] - signs[:, 1] * (bs * half_w)[..., None]
    corners_y = by[..., None] + signs[:, 0] * (bs * half_l)[..., None] + signs[:, 1] * (bc * half_w)[..., None]
    ux, uy, cos_half, distance = _cones(bx, by, corners_x, corners_y)
    depth = distance + half_l
    cos_half = np.where(real, cos_half, 2.0)
    drop = np.maximum(SENSOR_HEIGHT - height[blockers], 0.0).astype(np.float32)
    if len(buildings):
        fx = (buildings[None, :, :, 0] - viewer[:, None, None, 0]).astype(np.float32)
        fy = (buildings[None, :, :, 1] - viewer[:, None, None, 1]).astype(np.float32)
        b_ux, b_uy, b_cos, b_depth = _cones(fx.mean(-1), fy.mean(-1), fx, fy)
        ux, uy = np.concatenate([ux, b_ux], 1), np.concatenate([uy, b_uy], 1)
        cos_half, depth = np.concatenate([cos_half, b_cos], 1), np.concatenate([depth, b_depth], 1)
        drop = np.concatenate([drop, np.zeros_like(b_depth)], 1)
    nearest = np.argsort(depth, axis=1)
    return tuple(a[rows, nearest] for a in (ux, uy, cos_half, depth, drop))


def _seen_points(boxes: _Boxes, height: np.ndarray, in_range: np.ndarray,
                 occluders: tuple[np.ndarray, ...]) -> np.ndarray:
    """bool [T, A]: the agents `in_range` with a point (rear, centre or front) that the farthest occluder
    in front of it whose cone covers it does not hide."""
    num_steps = len(boxes.x)
    rows = np.arange(num_steps)[:, None]
    ux, uy, cos_half, depth, drop = occluders
    targets, target_real = _compact(in_range)
    tx, ty = boxes.x[rows, targets], boxes.y[rows, targets]
    tc, ts = boxes.cos[rows, targets], boxes.sin[rows, targets]
    along = boxes.length[targets][..., None] * np.array(_POINTS, dtype=np.float32)
    px, py = tx[..., None] + tc[..., None] * along, ty[..., None] + ts[..., None] * along
    pr = np.maximum(np.hypot(px, py), 1e-3).reshape(num_steps, -1)
    directions = np.stack([px.reshape(num_steps, -1) / pr, py.reshape(num_steps, -1) / pr], axis=-1)
    cones = np.stack([ux, uy], axis=1)  # [T, 2, O]
    covers = ((directions @ cones) > cos_half[:, None, :]) & (depth[:, None, :] < pr[..., None])
    count = covers.shape[-1]
    last = count - 1 - covers[..., ::-1].argmax(-1)  # the farthest occluder in front that covers the point
    covered = np.take_along_axis(covers, last[..., None], -1)[..., 0]
    rise = np.repeat(SENSOR_HEIGHT + MARGIN - height[targets].astype(np.float32), len(_POINTS), axis=1)
    o_drop, o_depth = drop[rows, last], depth[rows, last]
    hidden = covered & (pr * o_drop < o_depth * rise)
    seen_target = ~hidden.reshape(targets.shape + (len(_POINTS),)).all(-1) & target_real

    seen = np.zeros(in_range.shape, bool)
    seen[np.broadcast_to(rows, targets.shape)[target_real], targets[target_real]] = seen_target[target_real]
    return seen


def line_of_sight(
    viewer: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    height: np.ndarray,
    present: np.ndarray,
    occludes: np.ndarray,
    buildings: np.ndarray,
    sensor_range: float,
) -> np.ndarray:
    """bool [T, A]: which agents the viewer has in sight at each given step (arguments as `observed`)."""
    rx = (x - viewer[:, :1]).astype(np.float32)
    ry = (y - viewer[:, 1:]).astype(np.float32)
    r = np.hypot(rx, ry)
    in_range = present & (r <= sensor_range)
    cos_h, sin_h = np.cos(heading).astype(np.float32), np.sin(heading).astype(np.float32)
    boxes = _Boxes(rx, ry, cos_h, sin_h, length.astype(np.float32), width.astype(np.float32))
    occluders = _occluders(boxes, height, in_range & occludes[None, :] & (r > 0.5), viewer, buildings)
    return _seen_points(boxes, height, in_range, occluders)


def bridge_gaps(seen: np.ndarray, max_gap: int = _GAP_STEPS) -> np.ndarray:
    """[T, A] with runs of at most `max_gap` unseen steps between two seen ones filled in."""
    steps = np.arange(len(seen))[:, None]
    last = np.maximum.accumulate(np.where(seen, steps, -1), axis=0)
    upcoming = np.minimum.accumulate(np.where(seen, steps, len(seen) + max_gap + 1)[::-1], axis=0)[::-1]
    return seen | ((last >= 0) & (upcoming - last <= max_gap + 1))
