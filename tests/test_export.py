"""ONNX export (`ofmpnet.export`, `ofmpnet export`) checked in ONNX Runtime: every registered model at the
small preset (the README's "Export to ONNX" lists no exception, so none is skipped), on example inputs and
on the real WOMD scenes; a missing package or a disagreeing graph is one clear error and writes nothing."""

from __future__ import annotations

import json
import sys

import pytest
import torch

from ofmpnet import export, models
from ofmpnet.cli import main
from ofmpnet.data import read_scenes
from ofmpnet.errors import ExportError
from ofmpnet.export import (
    INPUT_NAMES,
    OUTPUT_NAME,
    TOLERANCE,
    export_onnx,
    onnx_session,
    onnxruntime_difference,
    run_onnx,
)
from ofmpnet.features import build_inputs
from ofmpnet.inference import load_model

MODELS = models.list_models()
WOMD_RECORDS = ("motion_data_one_example.tfrecord", "motion_data_one_scenario.tfrecord")
pytestmark = pytest.mark.usefixtures("one_thread")  # torch's threads, and so ONNX Runtime's


@pytest.fixture(scope="module")
def onnx():
    """The onnx module; the tests that export skip when an optional package of `ofmpnet[onnx]` is absent."""
    pytest.importorskip("onnxscript")
    pytest.importorskip("onnxruntime")
    return pytest.importorskip("onnx")


def _dims(value) -> list[int | str]:
    return [dim.dim_param or dim.dim_value for dim in value.type.tensor_type.shape.dim]


@pytest.mark.parametrize("name", MODELS)
def test_every_registered_model_exports_and_agrees_in_onnxruntime(name, onnx, tmp_path):
    torch.manual_seed(0)
    model = models.create(name, preset="small").eval()
    path = export_onnx(model, tmp_path / f"{name}.onnx", optimize=False)  # half the time; the checkpoint test optimises
    graph = onnx.load(path)
    assert max(opset.version for opset in graph.opset_import if opset.domain in ("", "ai.onnx")) >= 17
    assert [value.name for value in graph.graph.input] == list(INPUT_NAMES)
    assert [value.name for value in graph.graph.output] == [OUTPUT_NAME]
    (output,) = graph.graph.output
    assert output.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert _dims(output) == [1, model.num_waypoints, 4, *model.output_size]
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))  # not the export's own check
    difference = onnxruntime_difference(onnx_session(path), model, inputs)
    print(f"{name}: max |onnxruntime - torch| = {difference:.2e}")
    assert difference <= TOLERANCE


def test_the_demo_variant_of_swin_t_exports_and_agrees(onnx, tmp_path):
    """Swin-T with the demo config's options (both skips and the lane prior: the spreads' loops and in-place
    buffers) exports and agrees."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True,
                          lane_flow_prior=True).eval()
    path = export_onnx(model, tmp_path / "demo.onnx", optimize=False)
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    assert onnxruntime_difference(onnx_session(path), model, inputs) <= TOLERANCE


def test_a_model_of_three_classes_exports_its_vehicles_output(onnx, tmp_path):
    """The graph of a [B, K, 12, H, W] model gives the vehicles' [B, K, 4, H, W], channels 0..3 of the model's."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_unext", preset="small", output_classes=["vehicles", "pedestrians", "cyclists"])
    path = export_onnx(model.eval(), tmp_path / "three.onnx", optimize=False)
    (output,) = onnx.load(path).graph.output
    assert _dims(output) == [1, model.num_waypoints, 4, *model.output_size]
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        expected = model(inputs)[:, :, :4]
    assert (run_onnx(onnx_session(path), inputs) - expected).abs().max() <= TOLERANCE


def test_a_dynamic_batch_export_of_a_checkpoint_agrees_on_real_womd_scenes(onnx, womd_dir, small_checkpoint,
                                                                            tmp_path, capsys):
    """`ofmpnet export --checkpoint --dynamic-batch`, then both real records, as one batch and one by one."""
    out = tmp_path / "swin.onnx"
    assert main(["export", "--checkpoint", str(small_checkpoint), "--out", str(out), "--dynamic-batch"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary == {"out": str(out), "opset": export.OPSET, "inputs": list(INPUT_NAMES), "output": OUTPUT_NAME,
                       "batch_size": "dynamic", "onnxruntime_tolerance": TOLERANCE}
    graph = onnx.load(out).graph
    assert {_dims(value)[0] for value in [*graph.input, *graph.output]} == {"batch"}
    model = load_model(small_checkpoint)
    scenes = list(read_scenes([womd_dir / record for record in WOMD_RECORDS]))
    inputs = build_inputs(scenes, model.feature_config)
    assert inputs.batch_size == 2 and inputs.history_occupancy.sum() > 0 and inputs.agent_valid.any()
    session = onnx_session(out)
    differences = [onnxruntime_difference(session, model, batch)
                   for batch in (inputs, build_inputs(scenes[:1], model.feature_config))]
    print(f"real WOMD scenes: max |onnxruntime - torch| = {max(differences):.2e}")
    assert max(differences) <= TOLERANCE


def test_without_onnxruntime_export_is_one_clear_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # what an absent package gives `import`
    out = tmp_path / "cv.onnx"
    with pytest.raises(ExportError, match=r"ONNX export needs onnxruntime.*pip install 'ofmpnet\[onnx\]'"):
        export_onnx(models.create("cv", preset="small"), out)
    assert main(["export", "--model", "cv", "--preset", "small", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.splitlines()) == 1
    assert "pip install 'ofmpnet[onnx]'" in err
    assert not any(tmp_path.iterdir())


def test_a_graph_that_disagrees_is_not_written(onnx, monkeypatch, tmp_path):
    """The agreement check guards the file: nothing lands at the path, no temporary file stays, and the
    model gets its training mode back."""
    monkeypatch.setattr(export, "TOLERANCE", -1.0)  # no graph can agree
    model = models.create("cv", preset="small").train()
    with pytest.raises(ExportError, match="ONNX Runtime's output differs from torch's by .* at batch 1"):
        export_onnx(model, tmp_path / "cv.onnx")
    assert not any(tmp_path.iterdir())
    assert model.training
