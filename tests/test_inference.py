"""`Predictor`: the one way models predict (evaluate, predict, visualize): fp32 exactly the model's output,
bf16 autocast with a float32 output whose metrics stay close to fp32's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ofmpnet import models
from ofmpnet.cli import main
from ofmpnet.data import read_scenes
from ofmpnet.errors import ConfigError
from ofmpnet.evaluate import evaluate_models
from ofmpnet.inference import Predictor, load_model, predict, to_predictions
from ofmpnet.metrics import METRIC_NAMES, METRICS, compute_metrics
from ofmpnet.samples import SampleBuilder


def test_fp32_is_the_models_own_output_and_bf16_is_close_in_float32():
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small")
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        reference = model.eval()(inputs)
    assert torch.equal(Predictor(model)(inputs), reference)
    assert predict(model, inputs).keys() == to_predictions(reference).keys()
    bf16 = Predictor(model, precision="bf16")(inputs)
    assert bf16.dtype == torch.float32 and bf16.shape == reference.shape
    assert not torch.equal(bf16, reference)  # autocast did run in bf16
    probabilities = torch.sigmoid(bf16[:, :, :2]) - torch.sigmoid(reference[:, :, :2])
    assert probabilities.abs().max() < 0.05


def test_an_unknown_precision_is_a_config_error():
    with pytest.raises(ConfigError, match="precision must be one of fp32, bf16, not 'fp16'"):
        Predictor(load_model("cv", preset="small"), precision="fp16")


def test_bf16_metrics_stay_within_the_issue_bounds_of_fp32(sim_dataset: Path, small_checkpoint: Path):
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    fp32, bf16 = (evaluate_models([small_checkpoint], data, precision=precision)[0] for precision in ("fp32", "bf16"))
    for metric in METRICS:
        bound = 0.05 if metric.key.endswith("epe") else 0.005
        assert abs(bf16[metric.key] - fp32[metric.key]) <= bound, metric.key


def test_the_commands_take_the_precision(sim_dataset: Path, small_checkpoint: Path, tmp_path: Path):
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    assert main(["evaluate", "--checkpoint", str(small_checkpoint), "--data", data, "--precision", "bf16",
                 "--out", str(tmp_path), "--quiet"]) == 0
    (row,) = json.loads((tmp_path / "metrics.json").read_text())
    expected = evaluate_models([small_checkpoint], data, precision="bf16")[0]
    assert all(row[metric.key] == expected[metric.key] for metric in METRICS)


ALL_CLASSES = ["vehicles", "pedestrians", "cyclists"]


def _vehicle_predictions(output: torch.Tensor) -> dict[str, torch.Tensor]:
    """The metrics' grids of channels 0..3 of an output, by hand."""
    return {"observed_occupancy": torch.sigmoid(output[:, :, 0])[..., None],
            "occluded_occupancy": torch.sigmoid(output[:, :, 1])[..., None],
            "flow": output[:, :, 2:4].movedim(2, -1)}


def test_a_model_of_three_classes_reloads_predicts_and_evaluates_its_vehicles(sim_dataset: Path, tmp_path: Path):
    """A checkpoint of a 3-class model reloads as one (its overrides), and `to_predictions`, `predict` and
    `evaluate_models` take the vehicles' channels 0..3 of its [B, K, 12, H, W] output."""
    torch.manual_seed(0)
    overrides = {"output_classes": ALL_CLASSES}
    model = models.create("ofmpnet_unext", preset="small", **overrides).eval()
    path = tmp_path / "three.ckpt"
    torch.save({"state_dict": {f"model.{key}": value for key, value in model.state_dict().items()},
                "hyper_parameters": {"model": {"name": "ofmpnet_unext", "preset": "small", "overrides": overrides}}},
               path)
    loaded = load_model(path)
    assert list(loaded.output_classes) == ALL_CLASSES
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        output = model(inputs)
    assert output.shape[2] == 12 and not torch.equal(output[:, :, 2:4], output[:, :, 6:8])
    expected = _vehicle_predictions(output)
    for predictions in (to_predictions(output), predict(loaded, inputs)):
        assert predictions.keys() == expected.keys()
        assert all(torch.equal(predictions[key], expected[key]) for key in expected)

    records = sorted((sim_dataset / "tf_example" / "validation").iterdir())
    (row,) = evaluate_models([path], records, preset="small")
    builder = SampleBuilder(model.feature_config)
    singles = []
    for scene in read_scenes(records):
        sample = builder(scene)
        with torch.no_grad():
            scene_output = model(sample.inputs)
        singles.append(compute_metrics(sample.targets.truth_grids(), _vehicle_predictions(scene_output),
                                       model.feature_config.task))
    for name in METRIC_NAMES:
        mean = float(np.mean([single[name] for single in singles]))
        # A batch of scenes and one scene alone round the convolutions differently, and an AUC moves with every
        # cell that crosses one of its thresholds (1e-5 of flow-grounded AUC here).
        assert row[name] == pytest.approx(mean, rel=1e-4 if name.endswith("_auc") else 1e-5, abs=1e-7), name


def test_predict_scenes_takes_this_ranks_share_or_every_scene(monkeypatch, sim_dataset):
    """Under a process group of 2 (faked), rank 1's share of the 6 scenes is 3, with `shard=False` all 6 (what
    visualize asks for), the samples built in the workers or on the device; each batch comes with every
    predictor's predictions, and the bar counts the scenes."""
    import io

    from tqdm import tqdm

    from ofmpnet import inference

    data = sim_dataset / "tf_example" / "validation" / "*"
    model = load_model("cv", preset="small")
    predictors = [inference.Predictor(model), inference.Predictor(model)]

    def scenes(build_on: str = "worker", **options) -> list[str]:
        bar = tqdm(file=io.StringIO())
        ids = []
        loading = inference.Loading(batch_size=2, build_on=build_on)
        for batch, predictions in inference.predict_scenes(predictors, data, model.feature_config, loading=loading,
                                                           bar=bar, **options):
            assert len(predictions) == 2 and predictions[0].keys() == {"observed_occupancy", "occluded_occupancy",
                                                                       "flow"}
            ids += batch.scenario_ids
        assert bar.n == len(ids)
        return ids

    every = scenes()
    monkeypatch.setattr(inference, "rank_and_world_size", lambda: (1, 2))
    share = scenes()
    assert len(every) == 6 and len(share) == 3 and set(share) < set(every)
    assert scenes(shard=False) == every
    assert scenes("device", shard=False) == every  # the workers only parse, the batches are built here
