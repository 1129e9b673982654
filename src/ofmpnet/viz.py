"""Pictures of a model's predictions beside the truth, scene by scene (`ofmpnet visualize`).

Per scene it writes one PNG frame per waypoint (`OUT/<scenario_id>/waypoint_<k>.png`, k from 1) and an
animated GIF of them (`OUT/<scenario_id>.gif`); `OUT/index.html` lists the scenes with their metrics.

A frame is a grid of panels: one row per `ROWS` entry, truth on the left, prediction on the right; under
them, the scene's metrics (`METRICS`) at every waypoint (the frame's own column marked), then the legend. Each
panel is the output grid as the grids store it (row 0 at the top, the SDC heading up), every cell an
s x s block of pixels, drawn bottom-up so that the map sits under the agents:

1. the road map (`features.ROAD_MAP_CHANNELS`) in dim greys on a dark background, traffic lights and
   stop signs in dim red, amber and green;
2. the history: agents over the past second faintly, the current ones a little stronger (vehicles
   blue, pedestrians and cyclists green);
3. the row's layer, opaque where certain:
   - observed / occluded occupancy: the waypoint grid (truth) or the predicted probability, in heat
     colours with alpha p^(1/1.6) (Waymo's visualisation gamma);
   - flow: the backward flow (dx, dy) in Waymo's colour wheel (`flow_to_rgb`) wherever vehicles are
     (truth: all true vehicles; prediction: clip(observed + occluded)), with that occupancy as alpha;
     every flow panel of a scene shares one scale (the truth's largest flow) so colours compare across
     panels and waypoints;
   - flow-grounded occupancy: truth, the occupancy of all vehicles, clip(observed + occluded, 0, 1);
     prediction, the true flow-origin occupancy warped by the predicted flow times the predicted
     occupancy of all vehicles: what the metrics' flow-warped AUC and IoU score.
4. on the prediction panels only, the outline of the true occupancy that the row scores against (of all
   vehicles for flow), so that what is predicted and what is true show at a glance in one panel.
"""

from __future__ import annotations

import dataclasses
import functools
import html
import itertools
import math
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from ofmpnet.atomic import atomic_path
from ofmpnet.data.io import PathSpec, expand_paths
from ofmpnet.data.scene import STEP_SECONDS
from ofmpnet.errors import ConfigError
from ofmpnet.inference import Loading, Predictor, is_model_name, load_model, no_scenes, predict_scenes, scene_bar
from ofmpnet.losses import grounded_occupancy
from ofmpnet.metrics import METRICS, MetricsAccumulator
from ofmpnet.model_inputs import ROAD_MAP_CHANNELS, FeatureConfig
from ofmpnet.models.base import crop_to_output
from ofmpnet.samples import Batch
from ofmpnet.task import TaskConfig

# Panel rows: (key of SceneView.truth / .pred, title, what the prediction panel shows when not obvious).
ROWS = (
    ("observed", "observed occupancy", ""),
    ("occluded", "occluded occupancy", ""),
    ("flow", "flow", "backward flow where vehicles are"),
    ("grounded", "flow-grounded occupancy", "prediction: true origin warped by predicted flow x predicted occupancy"),
)
FRAME_MS = 500  # GIF frame duration: 2 frames a second
OCCUPANCY_GAMMA = 1.6  # alpha = p ** (1 / gamma): faint probabilities stay visible, as in Waymo's pictures
MIN_FLOW_SCALE = 1.0  # cells: the flow scale of a scene whose truth has no motion

BACKGROUND = (22, 24, 28)
# Road map channels, drawn in this order, and their colours; point features (stop signs, lights) are
# drawn as outlines, so that they do not look like agents.
ROAD_COLOURS = {
    "crosswalk": (48, 52, 60),
    "lane_center": (66, 70, 80),
    "road_line": (104, 108, 118),
    "road_edge": (140, 144, 154),
    "stop_sign": (150, 48, 48),
    "light_unknown": (110, 110, 110),
    "light_stop": (170, 52, 52),
    "light_caution": (170, 140, 40),
    "light_go": (50, 150, 80),
}
# History layers: (channel of `features.HISTORY_OCCUPANCY_CHANNELS`, colour); past alpha, current alpha.
POINT_CHANNELS = frozenset({"stop_sign", "light_unknown", "light_stop", "light_caution", "light_go"})
HISTORY_COLOURS = ((0, (80, 125, 200)), (1, (80, 175, 120)))
PAST_ALPHA, CURRENT_ALPHA = 0.22, 0.55
TRUTH_OUTLINE = (90, 220, 255)  # the true occupancy's outline over a prediction: cyan, apart from the heat colours
# Heat colour stops of occupancy probability 0 .. 1.
HEAT_STOPS = np.array([0.0, 0.4, 0.75, 1.0])
HEAT_COLOURS = np.array([(120, 20, 40), (220, 60, 30), (250, 150, 30), (255, 230, 90)], dtype=np.float32) / 255

MARGIN, GAP, ROW_LABEL, HEADER, FOOTER = 16, 12, 26, 84, 172
STRIP_LINE = 16


# --- Colours ------------------------------------------------------------------------------------------

def _rgb(colour: Sequence[int]) -> np.ndarray:
    return np.asarray(colour, dtype=np.float32) / 255


def _to_uint8(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image * 255), 0, 255).astype(np.uint8)


def flow_colours(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """float32 [..., 3] RGB in [0, 1] of flow [..., 2] (dx, dy) in Waymo's colour wheel (see `flow_to_rgb`)."""
    flow = np.asarray(flow, dtype=np.float32)
    dx, dy = flow[..., 0], flow[..., 1]
    magnitude = np.hypot(dx, dy)
    scale = float(magnitude.max(initial=0.0)) if max_magnitude is None else float(max_magnitude)
    saturation = np.minimum(magnitude / scale, 1.0) if scale > 0 else np.zeros_like(magnitude)
    hue = np.mod(np.arctan2(dx, dy), 2 * math.pi) / (2 * math.pi)
    # HSV -> RGB at value 1: channel n (R 5, G 3, B 1) is 1 - s * clip(min(k, 4 - k), 0, 1), k = (n + 6 h) mod 6.
    k = np.mod(np.array([5.0, 3.0, 1.0], dtype=np.float32) + 6 * hue[..., None], 6)
    return 1 - saturation[..., None] * np.clip(np.minimum(k, 4 - k), 0, 1)


def flow_to_rgb(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """uint8 [..., 3] RGB of backward flow [..., 2] (dx, dy), in the colour wheel of Waymo's
    `occupancy_flow_vis.flow_rgb_image`: hue = atan2(dx, dy) mod 2 pi over 2 pi (the reference swaps x
    and y: flow along +y, down the grid, is red, +x yellow-green, -y cyan, -x violet), saturation =
    |flow| / `max_magnitude` capped at 1, value 1, so zero flow is white, the reference's background.
    `max_magnitude` None takes the largest magnitude in `flow`, as the reference does per image."""
    return _to_uint8(flow_colours(flow, max_magnitude))


def heat_colours(probability: np.ndarray) -> np.ndarray:
    """float32 [..., 3] heat colours of occupancy probabilities: dark red (0) to orange to yellow (1)."""
    p = np.clip(np.asarray(probability, dtype=np.float32), 0, 1)
    return np.stack([np.interp(p, HEAT_STOPS, HEAT_COLOURS[:, c]) for c in range(3)], axis=-1).astype(np.float32)


def _over(base: np.ndarray, colour: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """`colour` composited over `base` ([H, W, 3]) with per-cell `alpha` [H, W]."""
    alpha = np.clip(alpha, 0, 1)[..., None]
    return base * (1 - alpha) + colour * alpha


# --- Panels (float32 RGB [H, W, 3] in [0, 1], one pixel a cell) ----------------------------------------

def _outline(mask: np.ndarray) -> np.ndarray:
    """The cells of `mask` [H, W] (0 .. 1) less its erosion by the 4-neighbourhood: its one-cell border."""
    padded = np.pad(mask, 1)
    inner = np.minimum.reduce([mask, padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    return mask - inner


def render_base(road_map: np.ndarray, history: np.ndarray) -> np.ndarray:
    """What every panel of a scene shows under its layer: the road map [len(ROAD_MAP_CHANNELS), H, W]
    and the history occupancy [2, T, H, W] (on the output grid) over the background."""
    image = np.broadcast_to(_rgb(BACKGROUND), road_map.shape[1:] + (3,)).copy()
    for name, colour in ROAD_COLOURS.items():
        layer = road_map[ROAD_MAP_CHANNELS.index(name)]
        image = _over(image, _rgb(colour), _outline(layer) if name in POINT_CHANNELS else layer)
    for channel, colour in HISTORY_COLOURS:
        image = _over(image, _rgb(colour), PAST_ALPHA * history[channel, :-1].max(axis=0))
        image = _over(image, _rgb(colour), CURRENT_ALPHA * history[channel, -1])
    return image


def render_occupancy(base: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
    """Occupancy [H, W] (0 .. 1) in heat colours over `base`; fully occupied cells hide it."""
    return _over(base, heat_colours(occupancy), np.clip(occupancy, 0, 1) ** (1 / OCCUPANCY_GAMMA))


def render_flow(base: np.ndarray, flow: np.ndarray, occupancy: np.ndarray, max_magnitude: float) -> np.ndarray:
    """Flow [H, W, 2] in the colour wheel over `base`, with `occupancy` [H, W] (where vehicles are) as alpha."""
    return _over(base, flow_colours(flow, max_magnitude), occupancy)


def flow_grounded_occupancy(origin: np.ndarray, flow: np.ndarray, observed: np.ndarray,
                            occluded: np.ndarray) -> np.ndarray:
    """[K, H, W]: `origin` [K, H, W] (the true flow-origin occupancy) backward-warped by `flow` [K, H, W, 2],
    each cell reading the origin at (x + dx, y + dy), times clip(observed + occluded, 0, 1): the loss's and
    the metrics' `losses.grounded_occupancy` of one scene."""
    observed, occluded, origin, flow = (torch.as_tensor(np.asarray(a, dtype=np.float32))[None]
                                        for a in (observed, occluded, origin, flow))
    return grounded_occupancy(observed, occluded, origin, flow.permute(0, 1, 4, 2, 3))[0].numpy()


@dataclasses.dataclass
class SceneView:
    """One scene on the output grid, numpy float32: the road map [C, H, W], the history occupancy
    [2, T, H, W] and, for truth and prediction, "observed", "occluded", "vehicles" (clip(observed +
    occluded)), "grounded" (flow-grounded occupancy) [K, H, W] and "flow" [K, H, W, 2]; and the scene's
    challenge metrics, overall and per waypoint (`MetricsAccumulator.compute` and `compute_per_waypoint`
    of this scene alone: None where a waypoint does not count for a metric)."""

    scenario_id: str
    road_map: np.ndarray
    history: np.ndarray
    truth: dict[str, np.ndarray]
    pred: dict[str, np.ndarray]
    metrics: dict[str, float | int]
    waypoint_metrics: list[dict[str, float | int | None]]

    @classmethod
    def from_grids(cls, scenario_id: str, road_map: np.ndarray, history: np.ndarray,
                   truth: Mapping[str, np.ndarray], pred: Mapping[str, np.ndarray], task: TaskConfig) -> SceneView:
        """From the metrics' layouts of one scene: truth observed, occluded, flow-origin occupancy
        [K, H, W, 1] and flow [K, H, W, 2]; prediction observed, occluded and flow; scored at `task`."""
        scores = MetricsAccumulator(task, sync_on_compute=False)  # this scene's alone, on any rank
        scores.update(truth, pred)
        def grids(source: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
            observed = np.asarray(source["observed_occupancy"], dtype=np.float32)[..., 0]
            occluded = np.asarray(source["occluded_occupancy"], dtype=np.float32)[..., 0]
            vehicles = np.clip(observed + occluded, 0, 1)  # the truth's flow-grounded occupancy
            return {"observed": observed, "occluded": occluded, "vehicles": vehicles, "grounded": vehicles,
                    "flow": np.asarray(source["flow"], dtype=np.float32)}

        true, predicted = grids(truth), grids(pred)
        predicted["grounded"] = flow_grounded_occupancy(
            np.asarray(truth["flow_origin_occupancy"], dtype=np.float32)[..., 0], predicted["flow"],
            predicted["observed"], predicted["occluded"])
        return cls(scenario_id, np.asarray(road_map, dtype=np.float32), np.asarray(history, dtype=np.float32),
                   true, predicted, scores.compute(), scores.compute_per_waypoint())

    @property
    def num_waypoints(self) -> int:
        return self.truth["observed"].shape[0]

    @functools.cached_property
    def base(self) -> np.ndarray:
        """float32 RGB [H, W, 3] under every panel: `render_base` of the road map and history."""
        return render_base(self.road_map, self.history)

    @functools.cached_property
    def flow_scale(self) -> float:
        """Cells of flow drawn at full saturation in every flow panel: the truth's largest, at least
        `MIN_FLOW_SCALE`."""
        return max(float(np.hypot(*np.moveaxis(self.truth["flow"], -1, 0)).max(initial=0.0)), MIN_FLOW_SCALE)

    def panels(self, waypoint: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """(truth, prediction) float32 RGB [H, W, 3] of every `ROWS` entry at 0-based `waypoint`; the
        prediction carries the outline of the truth it is scored against."""
        def panel(grids: dict[str, np.ndarray], key: str) -> np.ndarray:
            if key == "flow":
                return render_flow(self.base, grids["flow"][waypoint], grids["vehicles"][waypoint], self.flow_scale)
            return render_occupancy(self.base, grids[key][waypoint])

        def outlined(key: str) -> np.ndarray:
            truth = self.truth["vehicles" if key == "flow" else key][waypoint] > 0.5
            return _over(panel(self.pred, key), _rgb(TRUTH_OUTLINE), _outline(truth.astype(np.float32)))

        return [(panel(self.truth, key), outlined(key)) for key, _, _ in ROWS]


# --- Frames ------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Layout:
    """Pixel geometry of a frame of `len(ROWS)` x 2 panels of `height` x `width` cells, `scale` pixels a cell."""

    height: int
    width: int
    scale: int

    @property
    def panel_size(self) -> tuple[int, int]:
        """(width, height) of a panel in pixels."""
        return self.width * self.scale, self.height * self.scale

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frame in pixels."""
        panel_w, panel_h = self.panel_size
        return 2 * MARGIN + 2 * panel_w + GAP, HEADER + len(ROWS) * (ROW_LABEL + panel_h) + _strip_height() + FOOTER

    def panel_origin(self, row: int, column: int) -> tuple[int, int]:
        """(x, y) of the top-left pixel of panel (`row`, `column`); column 0 is the truth."""
        panel_w, panel_h = self.panel_size
        return MARGIN + column * (panel_w + GAP), HEADER + row * (ROW_LABEL + panel_h) + ROW_LABEL


def default_scale(height: int, width: int) -> int:
    """Pixels per cell that make a panel about 384 pixels wide: 3 for 128 cells, 2 for 256."""
    return max(1, round(384 / max(height, width)))


@functools.lru_cache(maxsize=None)
def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=size)


def _upscale(image: np.ndarray, scale: int) -> Image.Image:
    return Image.fromarray(_to_uint8(image).repeat(scale, axis=0).repeat(scale, axis=1))


def _colour_wheel(radius: int) -> Image.Image:
    """The flow colour wheel as a disc: the colour of the flow from its centre to each pixel, full at the rim."""
    offsets = np.arange(-radius, radius + 1, dtype=np.float32)
    flow = np.stack(np.meshgrid(offsets, offsets, indexing="xy"), axis=-1)  # (dx, dy) = (column, row) offsets
    inside = np.hypot(flow[..., 0], flow[..., 1]) <= radius
    image = np.where(inside[..., None], flow_colours(flow, radius), _rgb(BACKGROUND))
    return Image.fromarray(_to_uint8(image))


def _legend(draw: ImageDraw.ImageDraw, frame: Image.Image, top: int, flow_scale: float, task: TaskConfig) -> None:
    """The footer: heat scale, colour wheel and map/history key."""
    small, text = _font(12), (200, 200, 205)
    # Heat scale as it looks over the background.
    bar_w, bar_h, left = 180, 14, MARGIN
    p = np.linspace(0, 1, bar_w, dtype=np.float32)[None].repeat(bar_h, 0)
    bar = render_occupancy(np.broadcast_to(_rgb(BACKGROUND), (bar_h, bar_w, 3)), p)
    draw.text((left, top + 8), "occupancy probability", font=small, fill=text)
    frame.paste(Image.fromarray(_to_uint8(bar)), (left, top + 26))
    draw.text((left, top + 44), "0", font=small, fill=text)
    draw.text((left + bar_w, top + 44), "1", font=small, fill=text, anchor="ra")
    # Key of the map and history: a swatch per colour, then the label.
    key = (("road map", [ROAD_COLOURS["road_edge"]]),
           ("stop signs", [ROAD_COLOURS["stop_sign"]]),
           ("traffic lights: stop, caution, go",
            [ROAD_COLOURS[name] for name in ("light_stop", "light_caution", "light_go")]),
           ("vehicles, past 1 s / now", [HISTORY_COLOURS[0][1]]),
           ("pedestrians, cyclists", [HISTORY_COLOURS[1][1]]),
           ("true occupancy, over predictions", [TRUTH_OUTLINE]))
    for i, (label, colours) in enumerate(key):
        y = top + 66 + 16 * i
        for j, colour in enumerate(colours):
            draw.rectangle((left + 14 * j, y + 2, left + 14 * j + 10, y + 12), fill=colour)
        draw.text((left + 14 * len(colours) + 2, y), label, font=small, fill=text)
    # Colour wheel and the flow scale.
    radius = 40
    wheel_x = left + bar_w + 60
    frame.paste(_colour_wheel(radius), (wheel_x, top + 12))
    centre = (wheel_x + radius, top + 12 + radius)
    draw.text((centre[0] + radius + 4, centre[1]), "+x", font=small, fill=text, anchor="lm")
    draw.text((centre[0], centre[1] + radius + 2), "+y", font=small, fill=text, anchor="ma")
    seconds = task.waypoint_size * STEP_SECONDS
    speed = flow_scale / task.pixels_per_meter / seconds
    lines = ("flow (backward, dx, dy): hue = direction,",
             f"full colour = {flow_scale:.1f} cells per {seconds:g} s ({speed:.1f} m/s);",
             "it points to where the vehicle came from;",
             "white: a vehicle that does not move")
    for i, line in enumerate(lines):
        draw.text((wheel_x + 2 * radius + 30, top + 14 + 18 * i), line, font=small, fill=text)


def _strip_height() -> int:
    """The metric strip's height in pixels: a title, the waypoints, one line a metric of `METRICS`."""
    return 16 + STRIP_LINE * (len(METRICS) + 1)


def _format_metric(value: float | int | None, higher_is_better: bool) -> str:
    if value is None:
        return "-"
    return f"{value:.3f}" if higher_is_better else f"{value:.2f}"


def _metric_strip(draw: ImageDraw.ImageDraw, top: int, width: int, view: SceneView, waypoint: int) -> None:
    """The scene's metrics at every waypoint, a column a waypoint, the frame's own column boxed."""
    small, text, dim = _font(12), (200, 200, 205), (150, 152, 160)
    label_width = 150
    columns = view.num_waypoints + 1  # the waypoints, then the scene's overall value
    column_width = (width - 2 * MARGIN - label_width) // columns
    draw.text((MARGIN, top), "this scene's metrics per waypoint (EPE in cells, lower is better; the rest higher; "
              "-: the waypoint does not count for the metric)", font=small, fill=dim)
    first = top + 16

    def column_centre(column: int) -> int:
        return MARGIN + label_width + column * column_width + column_width // 2

    box_left = MARGIN + label_width + waypoint * column_width
    draw.rectangle((box_left + 2, first - 1, box_left + column_width - 2, first + STRIP_LINE * (len(METRICS) + 1) - 2),
                   outline=TRUTH_OUTLINE)
    for column in range(view.num_waypoints):
        draw.text((column_centre(column), first), str(column + 1), font=small, fill=text, anchor="ma")
    draw.text((column_centre(view.num_waypoints), first), "scene", font=small, fill=text, anchor="ma")
    for row, metric in enumerate(METRICS, start=1):
        y = first + STRIP_LINE * row
        draw.text((MARGIN, y), metric.label, font=small, fill=text)
        values = [entry[metric.key] for entry in view.waypoint_metrics] + [view.metrics[metric.key]]
        for column, value in enumerate(values):
            draw.text((column_centre(column), y), _format_metric(value, metric.higher_is_better), font=small,
                      fill=text, anchor="ma")


def render_frame(view: SceneView, waypoint: int, task: TaskConfig, scale: int, label: str) -> Image.Image:
    """The frame of 0-based `waypoint`: title, `ROWS` x (truth, prediction) panels (`Layout`), the
    metrics strip, legend. `label` names the prediction's model."""
    layout = Layout(*view.road_map.shape[1:], scale)
    frame = Image.new("RGB", layout.size, BACKGROUND)
    draw = ImageDraw.Draw(frame)
    title, text, dim = _font(18), (235, 235, 240), (150, 152, 160)
    seconds = (waypoint + 1) * task.waypoint_size * STEP_SECONDS
    draw.text((MARGIN, 12), f"scenario {view.scenario_id}", font=title, fill=text)
    draw.text((MARGIN, 36), f"waypoint {waypoint + 1}/{view.num_waypoints}: {seconds:g} s ahead",
              font=_font(15), fill=text)
    panel_w, _ = layout.panel_size
    for column, heading in enumerate(("truth", f"prediction: {label}")):
        x, _ = layout.panel_origin(0, column)
        draw.text((x + panel_w // 2, HEADER - 6), heading, font=_font(16), fill=text, anchor="md")
    for row, ((_, name, note), panels) in enumerate(zip(ROWS, view.panels(waypoint))):
        x, y = layout.panel_origin(row, 0)
        draw.text((x, y - 6), name, font=_font(15), fill=text, anchor="ld")
        if note:
            draw.text((x + draw.textlength(name, font=_font(15)) + 10, y - 7), note,
                      font=_font(12), fill=dim, anchor="ld")
        for column, panel in enumerate(panels):
            frame.paste(_upscale(panel, scale), layout.panel_origin(row, column))
    _metric_strip(draw, layout.size[1] - FOOTER - _strip_height(), layout.size[0], view, waypoint)
    _legend(draw, frame, layout.size[1] - FOOTER, view.flow_scale, task)
    return frame


# --- Files -------------------------------------------------------------------------------------------

def _file_name(scenario_id: str) -> str:
    """A scenario id safe as a file name (WOMD's are hex already)."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", scenario_id)


def write_scene(out: Path, view: SceneView, task: TaskConfig, scale: int, label: str) -> Path:
    """Writes the scene's frames `out/<id>/waypoint_<k>.png` and its GIF `out/<id>.gif` (returned)."""
    name = _file_name(view.scenario_id)
    frames = [render_frame(view, k, task, scale, label) for k in range(view.num_waypoints)]
    for k, frame in enumerate(frames, start=1):
        with atomic_path(out / name / f"waypoint_{k}.png") as temp:
            frame.save(temp, format="PNG")
    gif = out / f"{name}.gif"
    with atomic_path(gif) as temp:
        frames[0].save(temp, format="GIF", save_all=True, append_images=frames[1:], duration=FRAME_MS, loop=0)
    return gif


_PAGE_STYLE = """body{font-family:system-ui,sans-serif;background:#16181c;color:#e6e6ea;margin:24px}
table{border-collapse:collapse}th,td{padding:6px 10px;border-bottom:1px solid #333;text-align:right;vertical-align:top}
th:first-child,td:first-child{text-align:left}a{color:#8ab4f8}img{display:block;margin-top:6px}"""


def index_page(rows: Sequence[tuple[str, Mapping[str, float]]], num_waypoints: int, label: str, data: str) -> str:
    """The static index: one table row per (scenario id, metrics) with its GIF, frame links and the
    metrics in `metrics.METRICS`' columns (the scene's own values, as `compute_metrics` gives them)."""
    head = "".join(f'<th title="{column.key}">{column.label}</th>' for column in METRICS)
    body = []
    for scenario_id, metrics in rows:
        name = html.escape(_file_name(scenario_id))
        frames = " ".join(f'<a href="{name}/waypoint_{k}.png">{k}</a>' for k in range(1, num_waypoints + 1))
        cells = "".join(f'<td data-metric="{column.key}">{metrics[column.key]:.4f}</td>' for column in METRICS)
        body.append(f'<tr><td>{html.escape(scenario_id)}<a href="{name}.gif"><img src="{name}.gif" width="240" '
                    f'alt="{html.escape(scenario_id)}"></a>frames: {frames}</td>{cells}</tr>')
    return (f'<!doctype html>\n<html><head><meta charset="utf-8"><title>ofmpnet visualize: {html.escape(label)}</title>'
            f"<style>{_PAGE_STYLE}</style></head><body>\n<h1>{html.escape(label)}</h1>\n"
            f"<p>{len(rows)} scene(s) of {html.escape(data)}; metrics of each scene alone (EPE in cells, "
            f"lower is better; the rest higher is better).</p>\n"
            f"<table><thead><tr><th>scene</th>{head}</tr></thead><tbody>\n" + "\n".join(body)
            + "\n</tbody></table>\n</body></html>\n")


def scene_views(items: Batch, truth: Mapping[str, torch.Tensor], pred: Mapping[str, torch.Tensor],
                config: FeatureConfig) -> Iterator[SceneView]:
    """The `SceneView` of every scene of a batch, from its truth (`Targets.truth_grids`) and predictions."""
    truth = {key: value.cpu().numpy() for key, value in truth.items()}
    pred = {key: value.cpu().numpy() for key, value in pred.items()}
    road_map = items.inputs.road_map.cpu().numpy()
    history = crop_to_output(items.inputs.history_occupancy, config).cpu().numpy()
    for i, scenario_id in enumerate(items.scenario_ids):
        yield SceneView.from_grids(scenario_id, road_map[i], history[i],
                                   {key: value[i] for key, value in truth.items()},
                                   {key: value[i] for key, value in pred.items()}, config.task)


def visualize(source: str | os.PathLike, data: PathSpec, out: str | os.PathLike, *, scenes: int = 8,
              preset: str = "paper", scenario_ids: frozenset[str] | None = None, scale: int | None = None,
              device: torch.device | str = "cpu", precision: str = "fp32",
              progress: bool = True, build_on: str = "auto", weights: str = "ema") -> tuple[Path, list[str]]:
    """Frames, GIFs and `index.html` under `out` for the first `scenes` scenes of `data` (those in
    `scenario_ids` when given), predicted by `source` (a registered model at `preset`, or a checkpoint with its
    `weights`, `inference.WEIGHTS`), the
    samples built as `build_on` says (`samples.BUILD_ON`); returns the index page's path and the scenario ids
    shown."""
    if scenes < 1:
        raise ConfigError(f"scenes must be at least 1, not {scenes}")
    patterns = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    files = expand_paths(patterns)  # a bad path fails before the model loads
    model = load_model(source, preset=preset, device=device, weights=weights)
    predictor = Predictor(model, precision)
    config = model.feature_config
    label = str(source) if is_model_name(source) else Path(source).name
    scale = scale or default_scale(config.task.grid_height_cells, config.task.grid_width_cells)
    out = Path(out)
    rows: list[tuple[str, dict[str, float]]] = []
    with scene_bar("visualize", total=scenes, progress=progress) as bar:
        # Every process shows the same first scenes: one that a process group holds (after DDP training, say)
        # does not split them.
        for items, (pred,) in predict_scenes([predictor], files, config, scenario_ids=scenario_ids,
                                             loading=Loading(min(scenes, 4), build_on=build_on), shard=False):
            truth = items.targets.truth_grids()
            for view in itertools.islice(scene_views(items, truth, pred, config), scenes - len(rows)):
                write_scene(out, view, config.task, scale, label)
                rows.append((view.scenario_id, view.metrics))
                bar.update(1)
            if len(rows) == scenes:
                break
    if not rows:
        raise no_scenes(files, scenario_ids, "visualize")
    described = " ".join(map(str, patterns))
    with atomic_path(out / "index.html") as temp:
        temp.write_text(index_page(rows, config.task.num_waypoints, label, described), encoding="utf-8")
    return out / "index.html", [scenario_id for scenario_id, _ in rows]
