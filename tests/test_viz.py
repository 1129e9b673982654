"""`ofmpnet visualize`: the colour wheel, the panels against the grids, and the files the command writes."""

from __future__ import annotations

import colorsys
import json
import re

import numpy as np
import pytest
import torch
from PIL import Image

from ofmpnet import viz
from ofmpnet.cli import main
from ofmpnet.inference import load_model, predict, sample_batches
from ofmpnet.metrics import METRIC_NAMES, compute_metrics
from ofmpnet.model_inputs import ROAD_MAP_CHANNELS


def _wheel(hue: float, saturation: float = 1.0) -> np.ndarray:
    """The expected colour, by an independent HSV conversion (value 1)."""
    return np.rint(np.array(colorsys.hsv_to_rgb(hue, saturation, 1.0)) * 255)


@pytest.mark.parametrize(("flow", "hue"), [
    ((0.0, 1.0), 0.0),      # +y (down the grid): red
    ((1.0, 1.0), 0.125),    # orange
    ((1.0, 0.0), 0.25),     # +x: yellow-green
    ((0.0, -1.0), 0.5),     # -y: cyan
    ((-1.0, 0.0), 0.75),    # -x: violet
])
def test_flow_hue_follows_waymos_wheel(flow, hue):
    rgb = viz.flow_to_rgb(np.array([[flow]], dtype=np.float32))
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 1, 3)
    np.testing.assert_allclose(rgb[0, 0], _wheel(hue), atol=1)


def test_flow_saturation_grows_with_magnitude_and_zero_flow_is_the_background():
    magnitudes = np.array([0.0, 0.25, 0.5, 1.0, 2.0], dtype=np.float32)
    flow = np.stack([-magnitudes, np.zeros_like(magnitudes)], axis=-1)[None]  # along -x
    rgb = viz.flow_to_rgb(flow, max_magnitude=1.0)[0]
    np.testing.assert_array_equal(rgb[0], [255, 255, 255])  # the reference's white background
    hsv = np.array([colorsys.rgb_to_hsv(*(pixel / 255)) for pixel in rgb[1:]])
    np.testing.assert_allclose(hsv[:, 0], 0.75, atol=0.01)  # one direction, one hue
    np.testing.assert_allclose(hsv[:, 1], [0.25, 0.5, 1.0, 1.0], atol=0.01)  # saturates at max_magnitude
    # Without a scale, the largest magnitude in the image saturates, as in the reference.
    np.testing.assert_array_equal(viz.flow_to_rgb(flow)[0, -1], _wheel(0.75))
    np.testing.assert_array_equal(viz.flow_to_rgb(np.zeros((2, 2, 2))), np.full((2, 2, 3), 255))


def test_flow_grounded_occupancy_reads_the_origin_where_the_backward_flow_points():
    origin = np.zeros((1, 8, 8), dtype=np.float32)
    origin[0, 5, 2] = 1  # the vehicle one waypoint earlier
    flow = np.zeros((1, 8, 8, 2), dtype=np.float32)
    flow[0, 5, 4] = (-2, 0)  # it is now at column 4, having come from column 2
    observed = np.zeros((1, 8, 8), dtype=np.float32)
    observed[0, 5, 4] = 1  # predicted there
    occluded = np.zeros_like(observed)
    np.testing.assert_allclose(viz.flow_grounded_occupancy(origin, flow, observed, occluded), observed, atol=1e-6)
    # The opposite flow points at an empty origin cell.
    assert viz.flow_grounded_occupancy(origin, -flow, observed, occluded).max() == 0


@pytest.fixture(scope="module")
def scene(sim_dataset):
    """A simulated scene's `SceneView` with constant-velocity predictions (flow jittered to fractions),
    its truth and predictions, and the small task config."""
    model = load_model("cv", preset="small")
    items = next(sample_batches(sim_dataset / "tf_example" / "validation" / "*", model.feature_config, batch_size=1))
    truth = items.targets.truth_grids()
    pred = predict(model, items.inputs)
    pred["flow"] = pred["flow"] + 0.3 * torch.randn(pred["flow"].shape, generator=torch.Generator().manual_seed(0))
    view = next(viz.scene_views(items, truth, pred, model.feature_config))
    return view, truth, pred, model.feature_config.task


def test_flow_grounded_prediction_is_what_the_metrics_score(scene):
    view, truth, pred, task = scene
    grounded, all_truth = view.pred["grounded"], view.truth["grounded"]
    intersection = (grounded * all_truth).sum((1, 2))
    iou = intersection / (grounded.sum((1, 2)) + all_truth.sum((1, 2)) - intersection)
    present = all_truth.max((1, 2)) > 0
    assert present.all()
    metrics = compute_metrics(truth, pred, task)
    assert float(iou.mean()) == pytest.approx(metrics["vehicles_flow_warped_occupancy_iou"], abs=1e-5)


def test_truth_panels_match_the_grids_with_the_map_under_the_agents(scene):
    view, _, _, task = scene
    waypoint, scale = 2, 2
    frame = np.asarray(viz.render_frame(view, waypoint, task, scale, "cv"))
    layout = viz.Layout(task.grid_height_cells, task.grid_width_cells, scale)
    assert frame.shape == (layout.size[1], layout.size[0], 3)
    base = viz._to_uint8(view.base)
    occupied_colour = viz._to_uint8(viz.heat_colours(np.float32(1)))
    road_channels = [ROAD_MAP_CHANNELS.index(name) for name in ("lane_center", "road_line", "road_edge")]
    road = view.road_map[road_channels].max(0) > 0
    for row, (key, _, _) in enumerate(viz.ROWS):
        x, y = layout.panel_origin(row, 0)
        pixels = frame[y:y + task.grid_height_cells * scale, x:x + task.grid_width_cells * scale]
        cells = pixels[::scale, ::scale]
        np.testing.assert_array_equal(pixels, cells.repeat(scale, 0).repeat(scale, 1))  # one block a cell
        truth = view.truth["vehicles" if key == "flow" else key][waypoint] > 0
        # Empty cells show the map and history, untouched.
        np.testing.assert_array_equal(cells[~truth], base[~truth], err_msg=key)
        if key == "flow":
            expected = viz.flow_to_rgb(view.truth["flow"][waypoint], view.flow_scale)
            np.testing.assert_allclose(cells[truth], expected[truth], atol=1, err_msg=key)
        else:
            assert (cells[truth] == occupied_colour).all(), key
            assert not (cells[~truth] == occupied_colour).all(-1).any(), key
        if key in ("observed", "grounded"):
            assert (truth & road).any(), "the scene should have vehicles on the road map"


def test_prediction_panels_carry_the_true_outline_over_the_prediction(scene):
    view, _, _, task = scene
    waypoint, scale = 2, 2
    frame = np.asarray(viz.render_frame(view, waypoint, task, scale, "cv"))
    layout = viz.Layout(task.grid_height_cells, task.grid_width_cells, scale)
    outlined = 0
    for row, (key, _, _) in enumerate(viz.ROWS):
        x, y = layout.panel_origin(row, 1)
        cells = frame[y:y + task.grid_height_cells * scale:scale, x:x + task.grid_width_cells * scale:scale]
        truth = view.truth["vehicles" if key == "flow" else key][waypoint] > 0.5
        edge = viz._outline(truth.astype(np.float32)) > 0
        if key == "flow":
            plain = viz.render_flow(view.base, view.pred["flow"][waypoint], view.pred["vehicles"][waypoint],
                                    view.flow_scale)
        else:
            plain = viz.render_occupancy(view.base, view.pred[key][waypoint])
        assert (cells[edge] == viz.TRUTH_OUTLINE).all(), key
        np.testing.assert_array_equal(cells[~edge], viz._to_uint8(plain)[~edge], err_msg=key)
        outlined += int(edge.sum())
    assert outlined > 0, "the scene should have true vehicles at the waypoint"


def test_the_metrics_strip_holds_the_scene_per_waypoint_and_boxes_the_frames_waypoint(scene):
    view, truth, pred, task = scene
    assert view.metrics == compute_metrics(truth, pred, task)
    assert len(view.waypoint_metrics) == task.num_waypoints
    for name in METRIC_NAMES:  # the scene's value is the mean over the waypoints that count for it
        counted = [entry[name] for entry in view.waypoint_metrics if entry[name] is not None]
        assert view.metrics[name] == pytest.approx(float(np.mean(counted)) if counted else 0.0, abs=1e-6), name
    layout = viz.Layout(task.grid_height_cells, task.grid_width_cells, 1)
    strip_top = layout.size[1] - viz.FOOTER - viz._strip_height()
    boxes = []
    for waypoint in range(task.num_waypoints):
        strip = np.asarray(viz.render_frame(view, waypoint, task, 1, "cv"))[strip_top:layout.size[1] - viz.FOOTER]
        columns = np.flatnonzero((strip == viz.TRUTH_OUTLINE).all(-1).any(0))
        boxes.append((columns.min(), columns.max()))
    widths = {right - left for left, right in boxes}
    steps = {b[0] - a[0] for a, b in zip(boxes, boxes[1:])}
    assert len(widths) == 1 and len(steps) == 1 and steps.pop() > 0, boxes  # one box, moving a column a waypoint


def _index_rows(page: str) -> dict[str, dict[str, str]]:
    rows = {}
    for row in re.findall(r"<tr><td>(.*?)</tr>", page, flags=re.S):
        scenario_id = row.split("<", 1)[0]
        rows[scenario_id] = dict(re.findall(r'<td data-metric="(\w+)">([^<]*)</td>', row))
    return rows


def test_visualize_command_writes_frames_gifs_and_an_index(sim_dataset, tmp_path, capsys):
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    out = tmp_path / "viz"
    assert main(["visualize", "--model", "cv", "--preset", "small", "--data", data, "--out", str(out),
                 "--scenes", "2", "--scale", "1", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out) == {"scenes": 2, "out": str(out), "index": str(out / "index.html")}

    model = load_model("cv", preset="small")
    items = next(sample_batches(data, model.feature_config, batch_size=2))
    rows = _index_rows((out / "index.html").read_text())
    assert list(rows) == items.scenario_ids
    truth, pred = items.targets.truth_grids(), predict(model, items.inputs)
    for i, scenario_id in enumerate(items.scenario_ids):
        frames = sorted((out / scenario_id).glob("*.png"))
        assert [path.name for path in frames] == [f"waypoint_{k}.png" for k in range(1, 9)]
        with Image.open(out / f"{scenario_id}.gif") as gif:
            assert gif.n_frames == 8 and gif.info["loop"] == 0 and gif.info["duration"] == viz.FRAME_MS
            assert gif.size == Image.open(frames[0]).size
        metrics = compute_metrics({key: value[i:i + 1] for key, value in truth.items()},
                                  {key: value[i:i + 1] for key, value in pred.items()}, model.feature_config.task)
        assert rows[scenario_id] == {name: f"{metrics[name]:.4f}" for name in METRIC_NAMES}
    assert not list(out.rglob(".*")), "no temporary files may be left behind"

    # --scenario-ids picks the listed scenes only.
    (tmp_path / "ids.txt").write_text(items.scenario_ids[1] + "\n")
    assert main(["visualize", "--model", "cv", "--preset", "small", "--data", data, "--out", str(tmp_path / "one"),
                 "--scenario-ids", str(tmp_path / "ids.txt"), "--scale", "1", "--quiet"]) == 0
    assert list(_index_rows((tmp_path / "one" / "index.html").read_text())) == [items.scenario_ids[1]]
