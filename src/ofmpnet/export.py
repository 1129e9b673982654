"""ONNX export of a model, checked in ONNX Runtime before the file is written.

    path = export_onnx(model, "model.onnx")                      # batch 1
    path = export_onnx(model, "model.onnx", dynamic_batch=True)  # any batch
    output = run_onnx(onnx_session(path), inputs)                # [B, K, 4, H, W] float32: the vehicles'

The graph (ONNX opset OPSET, made by torch's dynamo exporter) has one input per `ModelInputs` field, named
after it and in field order (INPUT_NAMES: agent_valid is bool, the others float32), and one output,
OUTPUT_NAME, the vehicles' output [B, K, 4, H, W] float32 (`model_inputs.vehicle_output`: a model of several
`output_classes` is exported for the challenge's class). The model is exported in eval mode. Before the
file lands, onnx.checker checks it and ONNX Runtime runs it on the model's example inputs against the model
in fp32 (with `dynamic_batch`, at two batch sizes): the largest absolute difference must be at most
TOLERANCE.

The packages come with the optional extra: `pip install 'ofmpnet[onnx]'`; without them every function here
raises one ExportError saying so.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import logging
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import torch
from torch import nn

from ofmpnet.atomic import atomic_path
from ofmpnet.errors import ExportError
from ofmpnet.model_inputs import ModelInputs, vehicle_output
from ofmpnet.models.base import OccupancyFlowModel

if TYPE_CHECKING:
    import onnxruntime

OPSET = 18  # the opset of torch's dynamo exporter and onnxscript's torch library
INPUT_NAMES = tuple(field.name for field in dataclasses.fields(ModelInputs))
OUTPUT_NAME = "output"
TOLERANCE = 1e-3  # largest |ONNX Runtime - torch fp32| over the output
INSTALL = "pip install 'ofmpnet[onnx]'"


def _require(module: str) -> ModuleType:
    """The optional package `module`, or an ExportError that says how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        raise ExportError(f"ONNX export needs {module}, which cannot be imported ({error}): {INSTALL}") from None


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Holds back the exporter's chatter that says nothing about the model: torch.onnx's and onnx_ir's log
    lines below errors (torchvision absent, empty attributes), torch's own FutureWarnings, and its warnings
    about nn.LSTM's internal weight list and about the batch axis's name being shared by every input."""
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "onnx_ir")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            warnings.filterwarnings("ignore", r"The tensor attributes .*_flat_weights.* were assigned during export")
            warnings.filterwarnings("ignore", r"# The axis name: .* will not be used")
            yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


class _FieldInputs(nn.Module):
    """The model taking ModelInputs' fields as separate tensors (an ONNX graph's inputs are named tensors,
    not a dataclass) and giving the vehicles' output."""

    def __init__(self, model: OccupancyFlowModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, *fields: torch.Tensor) -> torch.Tensor:
        return vehicle_output(self.model(ModelInputs(*fields)))


def export_onnx(model: OccupancyFlowModel, path: str | os.PathLike, batch_size: int = 1,
                dynamic_batch: bool = False, optimize: bool = True) -> Path:
    """Writes `model` (in eval mode; its mode is restored after) as an ONNX graph to `path`, atomically, and
    returns the path. The graph takes batches of `batch_size` scenes, or of any size with `dynamic_batch`
    (traced at a batch of at least 2: torch.export fixes an axis that it sees at size 1). It is written only
    once onnx.checker passes it and ONNX Runtime agrees with the model within TOLERANCE. `optimize=False`
    skips onnxscript's graph optimisation (about half of the export's time; ONNX Runtime optimises the graph
    again when it loads it)."""
    onnx = _require("onnx")
    _require("onnxscript")  # the dynamo exporter's translator
    _require("onnxruntime")
    was_training = model.training
    model.eval()
    try:
        generator = torch.Generator().manual_seed(0)
        inputs = model.example_inputs(max(batch_size, 2) if dynamic_batch else batch_size, generator=generator)
        fields = tuple(getattr(inputs, name) for name in INPUT_NAMES)
        dynamic_shapes, checks = None, [inputs]
        if dynamic_batch:
            batch = torch.export.Dim("batch")
            dynamic_shapes = (tuple({0: batch} for _ in fields),)  # one axis, every input's (and the output's)
            checks.append(model.example_inputs(inputs.batch_size + 1, generator=generator))  # is it really free
        with atomic_path(path) as temp:
            with _quiet_exporter():
                torch.onnx.export(_FieldInputs(model).eval(), fields, temp, input_names=list(INPUT_NAMES),
                                  output_names=[OUTPUT_NAME], opset_version=OPSET, dynamo=True,
                                  dynamic_shapes=dynamic_shapes, external_data=False, verbose=False,
                                  optimize=optimize)
            onnx.checker.check_model(str(temp), full_check=True)
            session = onnx_session(temp)
            for check in checks:
                difference = onnxruntime_difference(session, model, check)
                if not difference <= TOLERANCE:  # NaN too
                    raise ExportError(f"ONNX Runtime's output differs from torch's by {difference:.3g} at batch "
                                      f"{check.batch_size} (more than {TOLERANCE:g}); {path} not written")
    finally:
        model.train(was_training)
    return Path(path)


def onnx_session(path: str | os.PathLike, threads: int | None = None) -> onnxruntime.InferenceSession:
    """An ONNX Runtime CPU session of an exported graph, on `threads` intra-op threads (default: as many as
    torch uses, so that it shares the machine as torch does)."""
    ort = _require("onnxruntime")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or torch.get_num_threads()
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def run_onnx(session: onnxruntime.InferenceSession, inputs: ModelInputs) -> torch.Tensor:
    """The exported model's output [B, K, 4, H, W] float32 for a batch, on the CPU."""
    feeds = {name: getattr(inputs, name).cpu().numpy() for name in INPUT_NAMES}
    (output,) = session.run([OUTPUT_NAME], feeds)
    return torch.from_numpy(output)


def onnxruntime_difference(session: onnxruntime.InferenceSession, model: OccupancyFlowModel,
                           inputs: ModelInputs) -> float:
    """Largest |ONNX Runtime - torch fp32| over the output of a batch: the session against `model`'s vehicle
    output (in its current mode; eval mode is the export's)."""
    with torch.inference_mode():
        expected = vehicle_output(model(inputs)).float().cpu()
    return (run_onnx(session, inputs) - expected).abs().max().item()
