"""Model speed: forward and training-step seconds per sample, on CPU and, when present, on the GPU.

    .venv/bin/python benchmarks/models.py [--models M ...] [--preset paper|small] [--batch-size B]
                                          [--threads 2] [--repeat 3] [--no-gpu] [--no-compile]

CPU: float32 and bf16 autocast, eager, `--threads` intra-op threads (2 by default, the machine the issue
measures on), and, where onnxruntime is installed, the forward of the model's ONNX export in ONNX Runtime on
as many threads. GPU: bf16 autocast, eager and `torch.compile`d. A forward is `inference.Predictor`'s (eval
mode, inference mode, the precision's autocast), what evaluate, predict and visualize run; a
training step is forward, `OccupancyFlowLoss`, backward and an AdamW step. Each figure is the best of
`--repeat` timed runs after warm-up runs, divided by the batch size. Prints JSON, one object per model.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch

from ofmpnet import models
from ofmpnet.export import export_onnx, onnx_session, run_onnx
from ofmpnet.inference import Predictor
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.model_inputs import ModelInputs
from ofmpnet.samples import Targets
from ofmpnet.timing import best_seconds


def random_targets(model: torch.nn.Module, batch_size: int, device: torch.device) -> Targets:
    """Sparse random targets of the model's output size."""
    generator = torch.Generator().manual_seed(0)
    k, (h, w) = model.num_waypoints, model.output_size

    def occupancy() -> torch.Tensor:
        return (torch.rand((batch_size, k, h, w), generator=generator) < 0.02).float().to(device)

    observed = occupancy()
    flow = torch.randn((batch_size, k, 2, h, w), generator=generator).to(device) * observed[:, :, None]
    return Targets(observed=observed, occluded=occupancy(), flow_origin=occupancy(), flow=flow)


def training_step(model: Callable[[ModelInputs], torch.Tensor], inputs: ModelInputs, targets: Targets,
                  loss_fn: OccupancyFlowLoss, optimiser: torch.optim.Optimizer, bf16: bool) -> Callable[[], None]:
    """One training step as a call: forward (under bf16 autocast with `bf16`), the loss's total, backward and
    an optimiser step."""
    device_type = inputs.history_flow.device.type

    def step() -> None:
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
            loss = loss_fn(model(inputs), targets)["total"]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    return step


def measure(
    name: str, preset: str, batch_size: int, device: torch.device, repeat: int, bf16: bool, compile_model: bool,
) -> dict[str, float]:
    """Forward and training-step seconds per sample of one model in one setting."""
    torch.manual_seed(0)
    model = models.create(name, preset).to(device)
    inputs: ModelInputs = model.example_inputs(batch_size, generator=torch.Generator().manual_seed(1)).to(device)
    targets = random_targets(model, batch_size, device)
    loss_fn = OccupancyFlowLoss()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)
    step_model = torch.compile(model) if compile_model else model
    warmup = 3 if compile_model else 1

    predictor = Predictor(model, "bf16" if bf16 else "fp32", compile=compile_model)

    def forward() -> None:
        predictor(inputs)

    forward_s = best_seconds(forward, repeat=repeat, warmup=warmup, device=device)
    model.train()
    train_s = best_seconds(training_step(step_model, inputs, targets, loss_fn, optimiser, bf16), repeat=repeat,
                           warmup=warmup, device=device)
    return {"forward_s_per_sample": forward_s / batch_size, "train_step_s_per_sample": train_s / batch_size}


def measure_onnxruntime(name: str, preset: str, batch_size: int, threads: int, repeat: int) -> dict[str, float]:
    """Forward seconds per sample of one model's ONNX export (`ofmpnet.export`) in ONNX Runtime on the CPU,
    on `threads` intra-op threads, for the inputs `measure` times torch on."""
    torch.manual_seed(0)
    model = models.create(name, preset)
    inputs = model.example_inputs(batch_size, generator=torch.Generator().manual_seed(1))
    with tempfile.TemporaryDirectory() as folder:
        session = onnx_session(export_onnx(model, Path(folder) / f"{name}.onnx", batch_size=batch_size), threads)
    forward_s = best_seconds(lambda: run_onnx(session, inputs), repeat=repeat)
    return {"forward_s_per_sample": forward_s / batch_size}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", help="models to time (default: all registered)")
    parser.add_argument("--preset", choices=["paper", "small"], default="paper")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2, help="CPU intra-op threads (default: 2)")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-cpu", action="store_true", help="skip the CPU timings")
    parser.add_argument("--no-gpu", action="store_true", help="skip the GPU timings even if a GPU is present")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile timings on the GPU")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    gpu = torch.cuda.is_available() and not args.no_gpu
    onnxruntime = importlib.util.find_spec("onnxruntime") is not None
    results = []
    for name in args.models or models.list_models():
        result: dict[str, object] = {"model": name, "preset": args.preset, "batch_size": args.batch_size}
        if not args.no_cpu:
            for precision in ("fp32", "bf16"):
                result[f"cpu_{precision}_{args.threads}_threads"] = measure(
                    name, args.preset, args.batch_size, torch.device("cpu"), args.repeat, bf16=precision == "bf16",
                    compile_model=False,
                )
            if onnxruntime:
                result[f"cpu_onnxruntime_{args.threads}_threads"] = measure_onnxruntime(
                    name, args.preset, args.batch_size, args.threads, args.repeat
                )
        if gpu:
            cuda = torch.device("cuda")
            result["gpu"] = torch.cuda.get_device_name(cuda)
            result["gpu_bf16_eager"] = measure(name, args.preset, args.batch_size, cuda, args.repeat, True, False)
            if not args.no_compile:
                result["gpu_bf16_compiled"] = measure(name, args.preset, args.batch_size, cuda, args.repeat, True, True)
        results.append(result)
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
