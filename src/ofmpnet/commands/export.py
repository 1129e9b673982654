"""`ofmpnet export`: a model as an ONNX graph, checked in ONNX Runtime (`ofmpnet.export`)."""

from __future__ import annotations

import argparse
import json

from ofmpnet.commands.options import add_model_source, positive_int
from ofmpnet.export import INPUT_NAMES, OPSET, OUTPUT_NAME, TOLERANCE, export_onnx
from ofmpnet.inference import load_model

HELP = "a model as an ONNX graph, checked in ONNX Runtime against torch"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_model_source(parser, precision=False)  # the graph is fp32
    parser.add_argument("--out", required=True, help="the .onnx file to write")
    parser.add_argument("--batch-size", type=positive_int, default=1,
                        help="scenes per batch of the graph (default: 1; the traced batch with --dynamic-batch)")
    parser.add_argument("--dynamic-batch", action="store_true", help="a graph that takes batches of any size")


def run(args: argparse.Namespace) -> int:
    """Exports (on the CPU) and prints a JSON summary of the graph's interface."""
    model = load_model(args.checkpoint or args.model, preset=args.preset, weights=args.weights)
    path = export_onnx(model, args.out, batch_size=args.batch_size, dynamic_batch=args.dynamic_batch)
    print(json.dumps({"out": str(path), "opset": OPSET, "inputs": list(INPUT_NAMES), "output": OUTPUT_NAME,
                      "batch_size": "dynamic" if args.dynamic_batch else args.batch_size,
                      "onnxruntime_tolerance": TOLERANCE}))
    return 0
