"""Challenge metrics: Waymo's golden values and unit case, a literal numpy port of the reference on
random small grids, edge cases, the data-set accumulator (also across two gloo processes) and the CLI entry."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torchmetrics
from hypothesis import example, given, settings
from hypothesis import strategies as st
from torchmetrics.utilities.data import dim_zero_sum

from ofmpnet import metrics
from ofmpnet.data import read_scenes
from ofmpnet.errors import MetricsError
from ofmpnet.grids import build_grids
from ofmpnet.metrics import (
    COUNT_NAMES,
    METRIC_NAMES,
    PRED_KEYS,
    WAYPOINT_COUNT_NAMES,
    MetricsAccumulator,
    compute_metrics,
    metrics_of_files,
    truth_from_grids,
)
from ofmpnet.task import TaskConfig

f32 = np.float32
CHALLENGE = TaskConfig()
TINY = TaskConfig(num_future_steps=40, num_waypoints=4, grid_height_cells=12, grid_width_cells=10)
SMALL = TaskConfig(grid_height_cells=32, grid_width_cells=24)


# ---------------------------------------------------------------------------------------------
# A literal port of the reference (waymo-open-dataset 1.6.1 + Keras AUC), float32 numpy, one
# waypoint at a time: an oracle for the vectorised, chunked implementation.

def _keras_pr_auc(truth: np.ndarray, pred: np.ndarray) -> np.float32:
    truth, pred = truth.ravel() != 0, np.clip(pred.ravel(), 0, 1).astype(f32)
    bucket = np.maximum(np.ceil(pred * f32(99)) - 1, 0).astype(np.int64)
    tp = np.cumsum(np.bincount(bucket[truth], minlength=100)[::-1])[::-1].astype(f32)
    fp = np.cumsum(np.bincount(bucket[~truth], minlength=100)[::-1])[::-1].astype(f32)
    fn = f32(truth.sum()) - tp
    p = tp + fp
    dtp, dp = tp[:-1] - tp[1:], p[:-1] - p[1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(dp > 0, dtp / dp, f32(0))
        intercept = tp[1:] - slope * p[1:]
        ratio = np.where((p[:-1] > 0) & (p[1:] > 0), p[:-1] / p[1:], f32(1))
        total = tp[1:] + fn[1:]
        increment = np.where(total > 0, slope * (dtp + intercept * np.log(ratio)) / total, f32(0))
    return f32(increment.sum(dtype=f32))


def _soft_iou(truth: np.ndarray, pred: np.ndarray) -> np.float32:
    intersection = np.mean(pred * truth, dtype=f32)
    union = np.mean(pred, dtype=f32) + np.mean(truth, dtype=f32) - intersection
    return f32(intersection / union) if union != 0 else f32(0)


def _epe(truth: np.ndarray, pred: np.ndarray) -> np.float32:
    exists = ((truth[..., 0] != 0) | (truth[..., 1] != 0)).astype(f32)[..., None]
    with np.errstate(over="ignore"):
        error = np.sqrt(np.sum(((truth - pred) * exists) ** 2, axis=-1, dtype=f32))
    count = exists.sum(dtype=np.float64)
    return f32(error.sum(dtype=np.float64) / count) if count else f32(0)


def _warp(origin: np.ndarray, flow: np.ndarray) -> np.ndarray:
    b, h, w = origin.shape
    padded = np.pad(origin, ((0, 0), (2, 2), (2, 2)))
    x = np.arange(w, dtype=f32)[None, None, :] + flow[..., 0] + f32(1) + f32(1)
    y = np.arange(h, dtype=f32)[None, :, None] + flow[..., 1] + f32(1) + f32(1)
    x0, y0 = np.clip(np.floor(x), 0, w + 2), np.clip(np.floor(y), 0, h + 2)
    ax, ay = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
    xi, yi, bi = x0.astype(np.int64), y0.astype(np.int64), np.arange(b)[:, None, None]
    tl, tr = padded[bi, yi, xi], padded[bi, yi, xi + 1]
    bl, br = padded[bi, yi + 1, xi], padded[bi, yi + 1, xi + 1]
    top, bottom = ax * (tr - tl) + tl, ax * (br - bl) + bl
    return ay * (bottom - top) + top


def reference_waypoints(true: dict, pred: dict, config: TaskConfig) -> list[dict]:
    """Per waypoint, the literal port's value of each metric that counts the waypoint (absent otherwise)."""
    waypoints = []
    has_obs, has_occ = {-1: True}, {-1: True}
    for k in range(config.num_waypoints):
        values = {}
        t_obs, t_occ = true["observed_occupancy"][:, k], true["occluded_occupancy"][:, k]
        p_obs, p_occ = pred["observed_occupancy"][:, k], pred["occluded_occupancy"][:, k]
        has_obs[k], has_occ[k] = t_obs.max() > 0, t_occ.max() > 0
        if has_obs[k]:
            values["vehicles_observed_auc"] = _keras_pr_auc(t_obs, p_obs)
            values["vehicles_observed_iou"] = _soft_iou(t_obs, p_obs)
        if has_occ[k]:
            values["vehicles_occluded_auc"] = _keras_pr_auc(t_occ, p_occ)
            values["vehicles_occluded_iou"] = _soft_iou(t_occ, p_occ)
        if (has_obs[k] and has_obs[k - 1]) or (has_occ[k] and has_occ[k - 1]):
            values["vehicles_flow_epe"] = _epe(true["flow"][:, k], pred["flow"][:, k])
            warped = _warp(true["flow_origin_occupancy"][:, k, ..., 0], pred["flow"][:, k])[..., None]
            grounded = np.clip(p_obs + p_occ, 0, 1) * warped
            all_truth = np.clip(t_obs + t_occ, 0, 1)
            values["vehicles_flow_warped_occupancy_auc"] = _keras_pr_auc(all_truth, grounded)
            values["vehicles_flow_warped_occupancy_iou"] = _soft_iou(all_truth, grounded)
        waypoints.append(values)
    return waypoints


# The metric that counts the waypoints of each count.
COUNTED_BY = dict(zip(COUNT_NAMES, ("vehicles_observed_auc", "vehicles_occluded_auc", "vehicles_flow_epe")))


def reference_numpy(true: dict, pred: dict, config: TaskConfig) -> dict:
    waypoints = reference_waypoints(true, pred, config)
    values = {name: [values[name] for values in waypoints if name in values] for name in METRIC_NAMES}
    counts = {count: len(values[name]) for count, name in COUNTED_BY.items()}
    return {**{name: float(np.mean(v, dtype=np.float64)) if v else 0.0 for name, v in values.items()}, **counts}


# Two float32 computations of one value in other orders differ by a few units in the last place (ulp): at an
# EPE of 28.77 one ulp is 1.9e-6, more than an absolute 1e-6. So a value passes within `tolerance` or within
# ROUNDING_ULPS of the reference's float32 value, whichever is larger; a wrong cell moves a metric by far more.
ROUNDING_ULPS = 16


def assert_metrics_close(ours: dict, theirs: dict, tolerance: float = 1e-5) -> None:
    for name in METRIC_NAMES:
        bound = max(tolerance, ROUNDING_ULPS * float(np.spacing(abs(f32(theirs[name])))))
        assert ours[name] == pytest.approx(theirs[name], abs=bound), name
    for name in COUNT_NAMES:
        assert ours[name] == theirs[name], name


# ---------------------------------------------------------------------------------------------
# Scenes

def random_scene(rng: np.random.Generator, config: TaskConfig, batch: int = 1) -> tuple[dict, dict]:
    """Sparse boxes moving one waypoint to the next, and a noisy prediction of them."""
    k, h, w = config.num_waypoints, config.grid_height_cells, config.grid_width_cells
    obs, occ, origin = (np.zeros((batch, k, h, w, 1), f32) for _ in range(3))
    flow = np.zeros((batch, k, h, w, 2), f32)
    for b in range(batch):
        for _ in range(rng.integers(1, 6)):
            y, x = rng.integers(0, h - 3), rng.integers(0, w - 3)
            dy, dx = rng.integers(-2, 3), rng.integers(-2, 3)
            target = occ if rng.random() < 0.3 else obs
            def box(j: int) -> tuple[slice, slice]:
                top, left = y + dy * j, x + dx * j
                return slice(max(top, 0), max(top + 3, 0)), slice(max(left, 0), max(left + 3, 0))

            for j in range(k):
                target[(b, j, *box(j))] = 1
                flow[(b, j, *box(j))] = (-dx + rng.normal(0, 0.1), -dy + rng.normal(0, 0.1))
                origin[(b, j, *box(j - 1))] = 1
    true = {"observed_occupancy": obs, "occluded_occupancy": occ, "flow": flow, "flow_origin_occupancy": origin}
    pred = {
        "observed_occupancy": np.clip(0.7 * obs + rng.uniform(0, 0.4, obs.shape), 0, 1).astype(f32),
        "occluded_occupancy": rng.uniform(0, 0.3, occ.shape).astype(f32),
        "flow": (flow + rng.normal(0, 0.7, flow.shape)).astype(f32),
    }
    return true, pred


def golden(womd_dir: Path) -> tuple[dict, dict, dict]:
    """The golden truth, the README's four predictions of it, and Waymo's metrics of them."""
    grids = np.load(womd_dir / "golden" / "one_example_challenge_grids.npz")
    stored = np.load(womd_dir / "golden" / "one_example_challenge_predictions.npz")
    true = {key: grids[f"waypoint/vehicles/{key}"] for key in metrics.TRUE_KEYS}
    obs, occ, flow = true["observed_occupancy"], true["occluded_occupancy"], true["flow"]
    u8 = lambda key: stored[key].astype(f32) / f32(255)  # noqa: E731
    predictions = {
        "perfect": (obs, occ, flow),
        "constant": (np.full_like(obs, f32(0.1)), np.full_like(obs, f32(0.05)), np.zeros_like(flow)),
        "random": (u8("random_obs_u8"), u8("random_occ_u8"), stored["random_flow_half_cells_i8"].astype(f32) / f32(2)),
        "noisy_truth": (np.clip(f32(0.7) * obs + f32(0.3) * u8("noisy_mix_u8"), 0, 1),
                        np.clip(f32(0.5) * occ + f32(0.5) * u8("random_occ_u8"), 0, 1), flow + f32(0.5)),
    }
    predictions = {name: dict(zip(metrics.PRED_KEYS, arrays)) for name, arrays in predictions.items()}
    expected = json.loads((womd_dir / "golden" / "one_example_challenge_metrics.json").read_text())
    return true, predictions, expected


def waymo_unit_case() -> tuple[dict, dict]:
    box = np.zeros((4, 8, 256, 256, 1), f32)
    true_box, pred_box = box.copy(), box.copy()
    true_box[:, :, 100:120, 100:120] = 1
    pred_box[:, :, 110:130, 110:130] = 1
    true = {"observed_occupancy": true_box, "occluded_occupancy": f32(0.2) * true_box,
            "flow": np.full((4, 8, 256, 256, 2), f32(0.5)), "flow_origin_occupancy": true_box}
    pred = {"observed_occupancy": pred_box, "occluded_occupancy": f32(0.2) * pred_box,
            "flow": np.full((4, 8, 256, 256, 2), f32(3.5))}
    return true, pred


# ---------------------------------------------------------------------------------------------
# Against Waymo

@pytest.mark.parametrize("name", ["perfect", "constant", "random", "noisy_truth"])
def test_golden_metrics(womd_dir: Path, name: str) -> None:
    true, predictions, expected = golden(womd_dir)
    assert_metrics_close(compute_metrics(true, predictions[name], CHALLENGE), expected[name])


def test_waymo_unit_case() -> None:
    true, pred = waymo_unit_case()
    expected = {
        "vehicles_observed_auc": 0.0717172, "vehicles_occluded_auc": 0.0717172,
        "vehicles_observed_iou": 0.142857149, "vehicles_occluded_iou": 0.0256410223,
        "vehicles_flow_epe": 4.24263191, "vehicles_flow_warped_occupancy_auc": 0.131904349,
        "vehicles_flow_warped_occupancy_iou": 0.105625018,
    }
    assert_metrics_close(compute_metrics(true, pred, CHALLENGE), {**expected, **dict.fromkeys(COUNT_NAMES, 8)})


@pytest.mark.parametrize("seed", range(3))
def test_matches_literal_port_on_random_scenes(seed: int) -> None:
    true, pred = random_scene(np.random.default_rng(seed), SMALL, batch=3)
    assert_metrics_close(compute_metrics(true, pred, SMALL), reference_numpy(true, pred, SMALL), 1e-6)


# Values that stress the edges: signed zeros, bucket edges k/99 and their float neighbours, above 1.
# (No negative values: with them a soft-IoU union can cancel to rounding noise, which no two
# summation orders agree on; negative predictions are checked against the reference elsewhere.)
_edges = [f32(i) / f32(99) for i in (0, 1, 2, 50, 98, 99)]
_values = st.sampled_from([f32(0), f32(-0.0), f32(1), f32(1.5), f32(0.3), *_edges,
                           *(np.nextafter(e, f32(2)) for e in _edges), *(np.nextafter(e, f32(0)) for e in _edges[1:])])


def _tiny_case_of(batch: int, seed: int, pool: list[np.float32], flow_scale: float) -> tuple[dict, dict]:
    """Sparse truth and a dense prediction on the TINY grid, their values drawn from `pool`."""
    shape = (batch, TINY.num_waypoints, TINY.grid_height_cells, TINY.grid_width_cells)
    rng = np.random.default_rng(seed)
    values = np.array(pool, f32)
    sparse = lambda p: (rng.random(shape + (1,)) < p) * values[rng.integers(0, 8, shape + (1,))]  # noqa: E731
    steps = [f32(-0.0), f32(0.5), f32(-1.25), f32(2.7), f32(30)]
    flow = (rng.random(shape + (2,)) < 0.3) * rng.choice(steps, shape + (2,))
    true = {"observed_occupancy": sparse(0.2).astype(f32), "occluded_occupancy": sparse(0.05).astype(f32),
            "flow": flow.astype(f32), "flow_origin_occupancy": sparse(0.2).astype(f32)}
    pred = {"observed_occupancy": values[rng.integers(0, 8, shape + (1,))],
            "occluded_occupancy": sparse(0.5).astype(f32),
            "flow": rng.normal(0, flow_scale, shape + (2,)).astype(f32)}
    return true, pred


_tiny_cases = st.builds(_tiny_case_of, st.integers(1, 3), st.integers(0, 2**32 - 1),
                        st.lists(_values, min_size=8, max_size=8), st.sampled_from([0.5, 3.0, 20.0]))


@settings(max_examples=60)
@given(_tiny_cases)
# The draw that once failed CI: an EPE of 28.7657, 1.27e-6 (0.67 ulp) from the port, past an absolute 1e-6.
@example(_tiny_case_of(1, 0, [f32(0)] * 7 + [f32(1)], 20.0))
def test_matches_literal_port_on_edge_values(case: tuple[dict, dict]) -> None:
    true, pred = case  # edge values include occupancy just above 1, which the reference takes as it comes
    ours = compute_metrics(true, pred, TINY, check_probabilities=False)
    assert_metrics_close(ours, reference_numpy(true, pred, TINY), 1e-6)


def test_chunking_does_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    true, pred = random_scene(np.random.default_rng(7), SMALL, batch=2)
    whole = compute_metrics(true, pred, SMALL)
    # 16 slices in chunks of 3: five full chunks and a remainder of one.
    monkeypatch.setitem(metrics.kernel._CHUNK_CELLS, "cpu", 3 * SMALL.grid_height_cells * SMALL.grid_width_cells)
    assert compute_metrics(true, pred, SMALL) == whole


# ---------------------------------------------------------------------------------------------
# Inputs and edge cases

def test_inputs_numpy_torch_and_unbatched_agree(womd_dir: Path) -> None:
    true, predictions, _ = golden(womd_dir)
    pred = predictions["noisy_truth"]
    expected = compute_metrics(true, pred, CHALLENGE)
    as_torch = {key: torch.from_numpy(value) for key, value in pred.items()}
    assert compute_metrics(true, as_torch, CHALLENGE) == expected
    batched = {key: value[None] for key, value in true.items()}
    assert compute_metrics(batched, pred, CHALLENGE) == expected


def test_strided_and_misaligned_tensors() -> None:
    true, pred = random_scene(np.random.default_rng(3), SMALL)
    expected = compute_metrics(true, pred, SMALL)
    flow = torch.from_numpy(true["flow"])
    storage = torch.zeros(flow.numel() + 1)
    misaligned = storage[1:].view(flow.shape).copy_(flow)  # odd storage offset
    transposed = torch.from_numpy(np.ascontiguousarray(pred["flow"].transpose(0, 1, 3, 2, 4))).transpose(2, 3)
    assert compute_metrics({**true, "flow": misaligned}, {**pred, "flow": transposed}, SMALL) == expected


def test_empty_truth_scores_zero() -> None:
    true, pred = random_scene(np.random.default_rng(0), SMALL)
    empty = {key: np.zeros_like(value) for key, value in true.items()}
    assert compute_metrics(empty, pred, SMALL) == {**dict.fromkeys(METRIC_NAMES, 0.0), **dict.fromkeys(COUNT_NAMES, 0)}


def test_all_zero_prediction() -> None:
    true, _ = waymo_unit_case()
    zeros = {key: np.zeros_like(true[key]) for key in metrics.PRED_KEYS}
    result = compute_metrics(true, zeros, CHALLENGE)
    prevalence = 400 / 65536  # every cell in bucket 0: precision = prevalence at every recall
    assert result["vehicles_observed_auc"] == pytest.approx(prevalence, rel=1e-6)
    assert result["vehicles_flow_warped_occupancy_auc"] == pytest.approx(prevalence, rel=1e-6)
    assert result["vehicles_observed_iou"] == result["vehicles_flow_warped_occupancy_iou"] == 0
    assert result["vehicles_flow_epe"] == pytest.approx(np.sqrt(0.5), rel=1e-6)
    assert result == pytest.approx(reference_numpy(true, zeros, CHALLENGE), abs=1e-6)


def test_out_of_range_probabilities_clip_for_auc_only() -> None:
    true, pred = random_scene(np.random.default_rng(4), SMALL)
    rng = np.random.default_rng(5)
    wild = {**pred, "observed_occupancy": rng.uniform(-1, 2, pred["observed_occupancy"].shape).astype(f32)}
    clipped = {**wild, "observed_occupancy": np.clip(wild["observed_occupancy"], 0, 1)}
    with pytest.raises(MetricsError, match="look like logits"):  # refused by default...
        compute_metrics(true, wild, SMALL)
    # ...and scored as the reference scores them when asked.
    ours = compute_metrics(true, wild, SMALL, check_probabilities=False)
    ours_clipped = compute_metrics(true, clipped, SMALL)
    assert ours["vehicles_observed_auc"] == ours_clipped["vehicles_observed_auc"]
    assert ours["vehicles_observed_iou"] != ours_clipped["vehicles_observed_iou"]  # IoU uses raw values
    assert_metrics_close(ours, reference_numpy(true, wild, SMALL), 1e-6)


def test_negative_zero_flow_is_no_flow() -> None:
    true, pred = random_scene(np.random.default_rng(6), SMALL)
    signed = {**true, "flow": np.where(true["flow"] == 0, f32(-0.0), true["flow"])}
    assert compute_metrics(signed, pred, SMALL) == compute_metrics(true, pred, SMALL)


@pytest.mark.parametrize(("role", "key", "value"), [
    ("pred", "observed_occupancy", np.nan), ("pred", "flow", np.nan), ("pred", "occluded_occupancy", np.inf),
    ("true", "flow_origin_occupancy", np.nan), ("true", "flow", -np.inf), ("true", "observed_occupancy", np.nan),
])
def test_non_finite_input_is_a_clear_error(role: str, key: str, value: float) -> None:
    true, pred = random_scene(np.random.default_rng(1), SMALL)
    arrays = true if role == "true" else pred
    arrays[key] = arrays[key].copy()
    arrays[key][0, 3, 5, 7, 0] = value
    with pytest.raises(MetricsError, match=rf"{role}\['{key}'\] holds NaN or infinite values"):
        compute_metrics(true, pred, SMALL)


def test_huge_finite_flow_scores_as_the_reference_until_its_epe_overflows() -> None:
    true, pred = random_scene(np.random.default_rng(2), SMALL)
    pred["flow"] = np.full_like(pred["flow"], f32(1e15))  # squares to 1e30: finite in float32
    assert_metrics_close(compute_metrics(true, pred, SMALL), reference_numpy(true, pred, SMALL), 1e-6)
    pred["flow"] = np.full_like(pred["flow"], f32(3e38))  # the reference's EPE is inf: ours refuses
    assert not np.isfinite(reference_numpy(true, pred, SMALL)["vehicles_flow_epe"])
    with pytest.raises(MetricsError, match=r"pred\['flow'\] holds flows up to 3e\+38 cells, so large that their "
                                           r"end-point error overflows float32"):
        compute_metrics(true, pred, SMALL)


def test_bad_inputs_name_the_key() -> None:
    true, pred = random_scene(np.random.default_rng(0), SMALL)
    with pytest.raises(MetricsError, match=r"pred\['flow'\] is missing"):
        compute_metrics(true, {k: v for k, v in pred.items() if k != "flow"}, SMALL)
    with pytest.raises(MetricsError, match=r"true\['observed_occupancy'\] has shape"):
        compute_metrics({**true, "observed_occupancy": true["observed_occupancy"][:, :4]}, pred, SMALL)
    with pytest.raises(MetricsError, match="scene"):
        compute_metrics(true, {k: np.concatenate([v, v]) for k, v in pred.items()}, SMALL)


# ---------------------------------------------------------------------------------------------
# The data-set accumulator

def _scenes(count: int, seed: int = 0) -> list[tuple[dict, dict]]:
    rng = np.random.default_rng(seed)
    return [random_scene(rng, SMALL) for _ in range(count)]


def _batch(scenes: list[tuple[dict, dict]]) -> tuple[dict, dict]:
    return tuple({key: np.concatenate([scene[i][key] for scene in scenes]) for key in scenes[0][i]} for i in range(2))


def assert_waypoints_close(ours: list[dict], theirs: list[dict], tolerance: float) -> None:
    assert len(ours) == len(theirs)
    for mine, other in zip(ours, theirs):
        assert mine == pytest.approx(other, abs=tolerance)


def test_accumulator_is_the_mean_of_single_scene_calls() -> None:
    scenes = _scenes(7)
    accumulator = MetricsAccumulator(SMALL)
    for part in (scenes[:1], scenes[1:4], scenes[4:]):  # batches of 1, 3 and 3 scenes
        accumulator.update(*_batch(part))
    singles = [compute_metrics(true, pred, SMALL) for true, pred in scenes]
    result = accumulator.compute()
    for name in METRIC_NAMES:
        assert result[name] == pytest.approx(np.mean([single[name] for single in singles]), abs=1e-6), name
    for name in COUNT_NAMES:  # counts stay counts: of (scene, waypoint) pairs
        assert result[name] == sum(single[name] for single in singles), name


def test_pooled_accumulator_is_one_big_batch() -> None:
    scenes = _scenes(5, seed=1)
    accumulator = MetricsAccumulator(SMALL, pooled=True)
    for true, pred in scenes:
        accumulator.update(true, pred)
    assert accumulator.compute() == pytest.approx(compute_metrics(*_batch(scenes), SMALL), abs=1e-7)


def test_per_waypoint_means_are_over_the_scenes_that_count_each_waypoint() -> None:
    scenes = _scenes(6, seed=4)
    # Scenes that count different waypoints: no observed vehicle at waypoint 3 of scene 0, no vehicle at
    # all at waypoint 0 of scene 1 (so neither its waypoint 0 nor 1 counts for flow).
    scenes[0][0]["observed_occupancy"][:, 3] = 0
    for key in ("observed_occupancy", "occluded_occupancy"):
        scenes[1][0][key][:, 0] = 0
    accumulator = MetricsAccumulator(SMALL)
    for part in (scenes[:2], scenes[2:]):
        accumulator.update(*_batch(part))
    result = accumulator.compute_per_waypoint()
    references = [reference_waypoints(true, pred, SMALL) for true, pred in scenes]
    assert len(result) == SMALL.num_waypoints
    for k, waypoint in enumerate(result):
        for name in METRIC_NAMES:
            values = [reference[k][name] for reference in references if name in reference[k]]
            if values:
                assert waypoint[name] == pytest.approx(np.mean(values), abs=1e-5), (k, name)
            else:
                assert waypoint[name] is None, (k, name)  # undefined, not 0
        for count, name in zip(WAYPOINT_COUNT_NAMES, COUNTED_BY.values()):
            assert waypoint[count] == sum(name in reference[k] for reference in references), (k, count)
    assert result[3]["num_scenes_with_observed_occupancy"] == 5
    assert result[0]["num_scenes_with_flow"] == result[1]["num_scenes_with_flow"] == 5
    overall = accumulator.compute()
    for count, name in zip(WAYPOINT_COUNT_NAMES, COUNT_NAMES):
        assert sum(waypoint[count] for waypoint in result) == overall[name]
    with pytest.raises(MetricsError, match="pooled"):
        MetricsAccumulator(SMALL, pooled=True).compute_per_waypoint()


@pytest.mark.parametrize("pooled", [False, True])
@pytest.mark.filterwarnings("ignore:The ``compute`` method:UserWarning")  # torchmetrics': compute after reset
def test_accumulators_merge(pooled: bool) -> None:
    scenes = _scenes(4, seed=2)
    whole, first, second = (MetricsAccumulator(SMALL, pooled=pooled) for _ in range(3))
    for i, scene in enumerate(scenes):
        whole.update(*scene)
        (first if i % 2 else second).update(*scene)
    first.merge(second)
    assert first.compute() == pytest.approx(whole.compute(), abs=1e-12)
    if not pooled:
        assert_waypoints_close(first.compute_per_waypoint(), whole.compute_per_waypoint(), 1e-12)
    with pytest.raises(MetricsError):
        first.merge(MetricsAccumulator(SMALL, pooled=not pooled))
    first.reset()
    assert first.compute() == {**dict.fromkeys(METRIC_NAMES, 0.0), **dict.fromkeys(COUNT_NAMES, 0)}
    if not pooled:
        empty = {**dict.fromkeys(METRIC_NAMES), **dict.fromkeys(WAYPOINT_COUNT_NAMES, 0)}
        assert first.compute_per_waypoint() == [empty] * SMALL.num_waypoints


def _accumulated(scenes: list[tuple[dict, dict]], pooled: bool = False) -> MetricsAccumulator:
    accumulator = MetricsAccumulator(SMALL, pooled=pooled)
    for true, pred in scenes:
        accumulator.update(true, pred)
    return accumulator


@pytest.mark.parametrize("pooled", [False, True])
def test_accumulator_state_is_torchmetrics_summed_state(pooled: bool) -> None:
    accumulator = _accumulated(_scenes(3, seed=5), pooled)
    assert isinstance(accumulator, torchmetrics.Metric)
    names = ["histograms", "iou_sums", "epe_sums", "has_occupancy"] if pooled else [
        "metric_sums", "waypoint_sums", "waypoint_counts", "count_scenes"]
    assert list(accumulator.metric_state) == ["scene_count", *names]
    # The library reduces every state across ranks, and by summing.
    assert all(reduce is dim_zero_sum for reduce in accumulator._reductions.values())
    for name, value in accumulator.metric_state.items():
        assert value.dtype == (torch.float64 if name.endswith("_sums") else torch.int64), name
    # Not distributed: sync and no sync agree, and computing (twice) leaves the state as it is.
    state = {name: value.clone() for name, value in accumulator.metric_state.items()}
    result = accumulator.compute()
    assert accumulator.compute() == result
    assert accumulator.num_scenes() == accumulator.num_scenes(sync=False) == 3
    assert all(torch.equal(value, state[name]) for name, value in accumulator.metric_state.items())


def test_merged_halves_equal_one_accumulator_of_all() -> None:
    scenes = _scenes(6, seed=6)
    whole, first, second = _accumulated(scenes), _accumulated(scenes[:3]), _accumulated(scenes[3:])
    first.merge(second)
    assert first.num_scenes() == 6
    assert first.compute() == pytest.approx(whole.compute(), abs=1e-12)
    assert first.compute() != pytest.approx(_accumulated(scenes[:3]).compute(), abs=1e-6)
    assert_waypoints_close(first.compute_per_waypoint(), whole.compute_per_waypoint(), 1e-12)
    assert second.num_scenes() == 3  # the merged-in accumulator is left as it was


_DDP_WORKER = textwrap.dedent("""
    import json, sys
    import numpy as np, torch.distributed as dist
    sys.path.insert(0, {tests!r})
    from test_metrics import SMALL, _scenes
    from ofmpnet.metrics import MetricsAccumulator
    rank = int(sys.argv[1])
    dist.init_process_group("gloo", init_method={store!r}, rank=rank, world_size=2)
    results = {{}}
    for pooled in (False, True):
        accumulator = MetricsAccumulator(SMALL, pooled=pooled)
        local = MetricsAccumulator(SMALL, pooled=pooled, sync_on_compute=False)
        mine = _scenes(5, seed=3)[rank::2]  # 3 scenes on rank 0, 2 on rank 1
        accumulator.update(*mine[0])
        results[f"{{pooled}} first"] = accumulator.compute()  # scenes 0 and 1; then back to this rank's own
        for true, pred in mine[1:]:
            accumulator.update(true, pred)
        for true, pred in mine:
            local.update(true, pred)
        results[str(pooled)] = accumulator.compute()
        results[f"{{pooled}} again"] = accumulator.compute()
        results[f"{{pooled}} own"] = local.compute()
        with accumulator.sync_context():  # synced by the caller: read as it is, and left synced for the caller
            results[f"{{pooled}} in context"] = [accumulator.compute(), accumulator._is_synced]
        results[f"{{pooled}} after context"] = accumulator.num_scenes(sync=False)
        results[f"{{pooled}} num_scenes"] = [accumulator.num_scenes(), accumulator.num_scenes(sync=False)]
        if not pooled:
            results["per_waypoint"] = accumulator.compute_per_waypoint()
            results["per_waypoint own"] = accumulator.compute_per_waypoint(sync=False)
    dist.barrier()  # both ranks done before either tears gloo down (a peer gone mid-teardown aborts the other)
    dist.destroy_process_group()
    print(json.dumps(results))
""")


def test_accumulator_across_two_gloo_processes(two_gloo_workers) -> None:
    outputs = two_gloo_workers(_DDP_WORKER)
    scenes = _scenes(5, seed=3)
    for pooled in (False, True):
        single = MetricsAccumulator(SMALL, pooled=pooled)
        for true, pred in _scenes(5, seed=3):
            single.update(true, pred)
        expected = single.compute()
        for output in outputs:
            assert output[str(pooled)] == pytest.approx(expected, abs=1e-6)
            if not pooled:
                assert_waypoints_close(output["per_waypoint"], single.compute_per_waypoint(), 1e-6)
        # Summed over the ranks (every call: no double counting), or this rank's own with sync_on_compute=False.
        first = _accumulated(scenes[:2], pooled).compute()
        for rank, result in enumerate(outputs):
            own = _accumulated(scenes[rank::2], pooled)
            assert result[str(pooled)] == pytest.approx(expected, abs=1e-12)
            assert result[f"{pooled} again"] == result[str(pooled)]
            assert result[f"{pooled} in context"] == [result[str(pooled)], True]
            assert result[f"{pooled} after context"] == len(scenes[rank::2])
            assert result[f"{pooled} first"] == pytest.approx(first, abs=1e-12)
            assert result[f"{pooled} own"] == pytest.approx(own.compute(), abs=1e-12)
            assert result[f"{pooled} own"] != pytest.approx(expected, abs=1e-6)
            assert result[f"{pooled} num_scenes"] == [5, len(scenes[rank::2])]
            if not pooled:
                assert_waypoints_close(result["per_waypoint"], single.compute_per_waypoint(), 1e-12)
                assert_waypoints_close(result["per_waypoint own"], own.compute_per_waypoint(), 1e-12)


# ---------------------------------------------------------------------------------------------
# CLI entry point and devices

def test_metrics_of_files(womd_dir: Path, tmp_path: Path) -> None:
    true, predictions, expected = golden(womd_dir)
    np.savez(tmp_path / "truth.npz", **{f"waypoint/vehicles/{key}": value for key, value in true.items()})
    np.savez(tmp_path / "pred.npz", **predictions["random"])
    result = metrics_of_files(tmp_path / "truth.npz", tmp_path / "pred.npz", womd_dir / "challenge_config.textproto")
    assert_metrics_close(result, expected["random"])
    json.dumps(result)
    np.savez(tmp_path / "bad.npz", flow=predictions["random"]["flow"])
    with pytest.raises(MetricsError, match="observed_occupancy"):
        metrics_of_files(tmp_path / "truth.npz", tmp_path / "bad.npz", CHALLENGE)
    with pytest.raises(MetricsError, match="not a readable npz"):
        metrics_of_files(tmp_path / "missing.npz", tmp_path / "pred.npz", CHALLENGE)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(womd_dir: Path) -> None:
    true, predictions, expected = golden(womd_dir)
    for name, pred in predictions.items():
        cuda = {key: torch.from_numpy(value).cuda() for key, value in pred.items()}
        result = compute_metrics(true, cuda, CHALLENGE)
        assert_metrics_close(result, expected[name])
        assert result == pytest.approx(compute_metrics(true, pred, CHALLENGE), abs=1e-6)


def test_logits_are_refused_with_the_remedy() -> None:
    true, pred = _scenes(1)[0]
    logits = {**pred, "observed_occupancy": (pred["observed_occupancy"] - 0.5) * 8}
    with pytest.raises(MetricsError, match=r"pred\['observed_occupancy'\] holds values in \[-\S+, \S+\], outside "
                                           r"\[0, 1\]: these look like logits: apply a sigmoid"):
        compute_metrics(true, logits, SMALL)
    bad_truth = {**true, "flow_origin_occupancy": true["flow_origin_occupancy"] * 2}
    with pytest.raises(MetricsError, match=r"true\['flow_origin_occupancy'\] .* outside \[0, 1\]"):
        compute_metrics(bad_truth, pred, SMALL)


def test_build_grids_output_reaches_compute_metrics_through_truth_from_grids(womd_dir: Path) -> None:
    scenes = list(read_scenes(str(womd_dir / "motion_data_one_example.tfrecord")))
    grids = build_grids(scenes, CHALLENGE)
    truth = truth_from_grids(grids)
    perfect = {key: truth[key] for key in PRED_KEYS}
    assert compute_metrics(truth, perfect, CHALLENGE)["vehicles_observed_auc"] == pytest.approx(1.0)
    with pytest.raises(MetricsError, match=r"these are build_grids' keys, pass metrics.truth_from_grids\(grids\)"):
        compute_metrics(grids, perfect, CHALLENGE)
    with pytest.raises(MetricsError, match="the grids lack"):
        truth_from_grids(build_grids(scenes, CHALLENGE, keys=["waypoint/vehicles/flow"]))
