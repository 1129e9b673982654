"""Side by side with the authors' OFMPNet code: the paper Swin-T's forward and training step, batch 1, on the CPU
at the same number of threads, for issue 14's targets (bf16 forward >= 5x the original's fp32 forward, training
step >= 4x).

    git clone https://github.com/YoushaaMurhij/OFMPNet /path/to/OFMPNet    # once, by hand: nothing downloads here
    .venv/bin/python benchmarks/original.py --original /path/to/OFMPNet [--threads 2] [--repeat 3]

The original is imported from that checkout as its tools/train.py:133-139 builds it: `OFMPNet(cfg,
actor_only=True, sep_actors=False, fg_msa=True, fg=True)` with the Swin-T cfg, `OGMFlow_loss(use_gt=True,
focal loss, weights 1000/1000/1/1000)` on its configs/waymo_ofp.config, NAdam at 1e-4. Its imports that the
timed path never calls are stood in for: torchinfo's `summary` (a print), torchvision (its `ops` is imported,
unused, and torchvision does not import beside this torch), sklearn where absent; Waymo's protos are ours,
compiled from the same .proto files. Ours is the built-in config `womd/ofmpnet_swin_t`'s model, loss and optimizer;
its forward is `inference.Predictor`'s. Inputs are random, of each side's own shapes, with sparse occupancy.
Each figure is the best of `--repeat` runs after a warm-up run (`models.best_seconds`). Prints one JSON object.

It also prints our compute floor: the GFLOP of our forward and training step (`torch.utils.flop_counter`:
matmuls, convolutions and attention, forward and backward) over this machine's float32 GEMM rate (the best of
`--repeat` 4096^3 matmuls at the same threads): the time the same computation would take if all of it ran as
fast as a large fp32 GEMM does here, and the fraction of that rate we reach. A target beyond that floor is out
of fp32's reach on this machine without removing computation.
"""

from __future__ import annotations

import argparse
import importlib.machinery
import json
import sys
import types
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from models import best_seconds, random_targets, training_step  # benchmarks/models.py, this script's neighbour

if TYPE_CHECKING:
    from ofmpnet.losses import OccupancyFlowLoss
    from ofmpnet.model_inputs import ModelInputs
    from ofmpnet.models.base import OccupancyFlowModel
    from ofmpnet.run_config import RunConfig
    from ofmpnet.samples import Targets

REPO = Path(__file__).resolve().parents[1]
PAPER_ROW = "womd/ofmpnet_swin_t"  # a built-in config
SWIN_T = dict(input_size=(512, 512), window_size=8, embed_dim=96, depths=[2, 2, 2], num_heads=[3, 6, 12])
WAYPOINTS, CHANNELS = 8, 4
CPU = torch.device("cpu")


def _stand_in(name: str, **attributes: object) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__spec__ = importlib.machinery.ModuleSpec(name, None)
    module.__dict__.update(attributes)
    sys.modules[name] = module
    return module


def import_original(checkout: Path) -> types.SimpleNamespace:
    """The original's OFMPNet, OGMFlow_loss, WaypointGrids and task config, from a checkout."""
    if not (checkout / "core" / "models" / "OFMPNet.py").is_file():
        sys.exit(f"{checkout}: not a checkout of YoushaaMurhij/OFMPNet (no core/models/OFMPNet.py)")
    import torchmetrics.classification  # noqa: F401  (probes for torchvision before the stand-in exists)
    from google.protobuf import text_format

    from ofmpnet.protos import occupancy_flow_metrics_pb2, scenario_pb2

    _stand_in("torchinfo", summary=lambda *args, **kwargs: None)
    _stand_in("torchvision", ops=_stand_in("torchvision.ops"))
    protos = _stand_in("waymo_open_dataset.protos", occupancy_flow_metrics_pb2=occupancy_flow_metrics_pb2,
                       scenario_pb2=scenario_pb2)
    _stand_in("waymo_open_dataset", protos=protos)
    sys.modules["waymo_open_dataset.protos.occupancy_flow_metrics_pb2"] = occupancy_flow_metrics_pb2
    sys.modules["waymo_open_dataset.protos.scenario_pb2"] = scenario_pb2
    try:
        import sklearn.metrics  # noqa: F401
    except ImportError:
        _stand_in("sklearn", metrics=_stand_in("sklearn.metrics"))
    sys.path.insert(0, str(checkout))
    from core.losses.loss import OGMFlow_loss
    from core.models.OFMPNet import OFMPNet
    from core.utils.occupancy_flow_grids import WaypointGrids

    config = occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig()
    text_format.Parse((checkout / "configs" / "waymo_ofp.config").read_text(), config)
    return types.SimpleNamespace(OFMPNet=OFMPNet, OGMFlow_loss=OGMFlow_loss, WaypointGrids=WaypointGrids,
                                 config=config)


def _sparse(*shape: int, generator: torch.Generator) -> torch.Tensor:
    return (torch.rand(shape, generator=generator) < 0.02).float()


def measure_original(checkout: Path, repeat: int) -> dict[str, float]:
    """The original's fp32 forward (eval, no_grad) and training step, seconds."""
    original = import_original(checkout)
    torch.manual_seed(0)
    model = original.OFMPNet(SWIN_T, actor_only=True, sep_actors=False, fg_msa=True, fg=True)
    g = torch.Generator().manual_seed(1)
    inputs = dict(ogm=_sparse(1, 512, 512, 11, 2, generator=g), map_img=torch.rand(1, 256, 256, 3, generator=g),
                  obs=torch.randn(1, 48, 11, 8, generator=g), occ=torch.randn(1, 16, 11, 8, generator=g),
                  mapt=torch.randn(1, 256, 10, 7, generator=g), flow=torch.randn(1, 512, 512, 2, generator=g))
    truth = original.WaypointGrids()
    for _ in range(WAYPOINTS):
        observed = _sparse(1, 256, 256, 1, generator=g)
        truth.vehicles.observed_occupancy.append(observed)
        truth.vehicles.occluded_occupancy.append(_sparse(1, 256, 256, 1, generator=g))
        truth.vehicles.flow.append(torch.randn(1, 256, 256, 2, generator=g) * observed)
        truth.vehicles.flow_origin_occupancy.append(_sparse(1, 256, 256, 1, generator=g))
    loss_fn = original.OGMFlow_loss(original.config, no_use_warp=False, use_pred=False, use_gt=True,
                                    ogm_weight=1000.0, occ_weight=1000.0, flow_origin_weight=1000.0,
                                    flow_weight=1.0, use_focal_loss=True)
    optimizer = torch.optim.NAdam(model.parameters(), lr=1e-4)

    def logits(output: torch.Tensor):
        grids = original.WaypointGrids()
        for k in range(WAYPOINTS):
            channels = output[..., k * CHANNELS:(k + 1) * CHANNELS]
            grids.vehicles.observed_occupancy.append(channels[..., :1])
            grids.vehicles.occluded_occupancy.append(channels[..., 1:2])
            grids.vehicles.flow.append(channels[..., 2:])
        return grids

    def forward() -> None:
        with torch.no_grad():
            model(**inputs, training=False)

    def train_step() -> None:
        output = model(**inputs)
        terms = loss_fn(true_waypoints=truth, pred_waypoint_logits=logits(output),
                        curr_ogm=inputs["ogm"][:, :, :, -1, 0])
        optimizer.zero_grad()
        torch.sum(sum(terms.values())).backward()
        optimizer.step()

    model.eval()
    forward_s = best_seconds(forward, CPU, repeat, warmup=1)
    model.train()
    return {"forward_fp32_s": forward_s, "train_step_fp32_s": best_seconds(train_step, CPU, repeat, warmup=1)}


def _our_paper_row() -> tuple[RunConfig, OccupancyFlowModel, OccupancyFlowLoss, ModelInputs, Targets]:
    """The paper row's run config, its model and loss (seeded), and one example batch's inputs and targets."""
    from ofmpnet.run_config import load_run_config
    from ofmpnet.training import OccupancyFlowModule

    run = load_run_config(PAPER_ROW)
    torch.manual_seed(0)
    module = OccupancyFlowModule(run.to_dict())
    inputs = module.model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    return run, module.model, module.criterion, inputs, random_targets(module.model, 1, CPU)


def measure_ours(repeat: int) -> dict[str, float]:
    """Our paper-row Swin-T: fp32 and bf16 forwards through Predictor, their largest output differences,
    and fp32 and bf16-mixed training steps with the row's loss and optimizer, seconds."""
    from ofmpnet.inference import Predictor
    from ofmpnet.run_config import OPTIMIZERS

    run, model, criterion, inputs, targets = _our_paper_row()
    optimizer = OPTIMIZERS[run.optimizer.name](model.parameters(), lr=run.optimizer.lr)
    result: dict[str, float] = {}
    outputs = {}
    for precision in ("fp32", "bf16"):
        predictor = Predictor(model, precision)
        result[f"forward_{precision}_s"] = best_seconds(lambda: predictor(inputs), CPU, repeat, warmup=1)
        outputs[precision] = predictor(inputs)
    bf16, fp32 = outputs["bf16"], outputs["fp32"]
    result["bf16_max_probability_difference"] = float((bf16[:, :, :2].sigmoid() - fp32[:, :, :2].sigmoid()).abs().max())
    result["bf16_max_flow_difference_cells"] = float((bf16[:, :, 2:] - fp32[:, :, 2:]).abs().max())
    model.train()
    for precision in ("fp32", "bf16"):
        step = training_step(model, inputs, targets, criterion, optimizer, bf16=precision == "bf16")
        result[f"train_step_{precision}_s"] = best_seconds(step, CPU, repeat, warmup=1)
    return result


def measure_compute_floor(repeat: int) -> dict[str, float]:
    """GFLOP of our paper-row forward and training step, this machine's fp32 GEMM GFLOPS, and the seconds that
    rate needs for each: about the floor of any fp32 implementation of the same computation."""
    from torch.utils.flop_counter import FlopCounterMode

    _, model, criterion, inputs, targets = _our_paper_row()
    model.train()
    with FlopCounterMode(display=False) as forward_counter:
        output = model(inputs)
    with FlopCounterMode(display=False) as backward_counter:
        criterion(output, targets)["total"].backward()
    forward, backward = forward_counter.get_total_flops(), backward_counter.get_total_flops()
    a, b = torch.randn(4096, 4096), torch.randn(4096, 4096)
    gemm_s = best_seconds(lambda: a @ b, CPU, repeat, warmup=1)
    rate = 2 * 4096 ** 3 / gemm_s
    return {"forward_gflop": forward / 1e9, "train_step_gflop": (forward + backward) / 1e9,
            "fp32_gemm_gflops": rate / 1e9, "forward_floor_s": forward / rate,
            "train_step_floor_s": (forward + backward) / rate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--original", type=Path, required=True, help="a checkout of YoushaaMurhij/OFMPNet")
    parser.add_argument("--threads", type=int, default=2, help="CPU intra-op threads for both (default: 2)")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    original, ours = measure_original(args.original, args.repeat), measure_ours(args.repeat)
    floor = measure_compute_floor(args.repeat)
    floor["forward_fp32_fraction_of_floor"] = floor["forward_floor_s"] / ours["forward_fp32_s"]
    floor["train_step_fp32_fraction_of_floor"] = floor["train_step_floor_s"] / ours["train_step_fp32_s"]
    base = original["forward_fp32_s"]
    print(json.dumps({
        "threads": args.threads, "batch_size": 1, "original": original, "ours": ours, "compute_floor": floor,
        "speedup": {"forward_fp32": base / ours["forward_fp32_s"], "forward_bf16": base / ours["forward_bf16_s"],
                    "train_step_fp32": original["train_step_fp32_s"] / ours["train_step_fp32_s"],
                    "train_step_bf16": original["train_step_fp32_s"] / ours["train_step_bf16_s"],
                    "forward_fp32_at_floor": base / floor["forward_floor_s"],
                    "train_step_fp32_at_floor": original["train_step_fp32_s"] / floor["train_step_floor_s"]},
    }, indent=2))


if __name__ == "__main__":
    main()
