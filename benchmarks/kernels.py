"""Times the layouts that the models choose on the CPU against the plain way, side by side, as JSON.

- `flow_speed`: the flow features' speed sqrt(dx^2 + dy^2) elementwise (`models.swin._flow_features`) against
  `torch.linalg.vector_norm` over the channel dim, on the flow of one paper-size batch;
- `temporal_mix`: `models.swin.TemporalMix` (a 2D conv of kernel (k, 1) over [B, C, K, H*W]) against the
  Conv3d of kernel (k, 1, 1) it holds the weights of, forward and forward + backward, at the model's size;
- `bilinear`: `models.layers.resize.bilinear` (channels_last) against `F.interpolate` in the default layout,
  2x upsampling of [8, 96, 64, 64];
- `patch_embed`: `models.layers.swin.PatchEmbed`'s strided conv in channels_last against the default layout,
  on 22 channels at 512 x 512.

Each entry gives both times in ms (the best of --repeat, `ofmpnet.timing.best_seconds`), their ratio, and
the largest difference of the results. Run: `.venv/bin/python benchmarks/kernels.py --threads 1`.
"""

from __future__ import annotations

import argparse
import json
import platform
from collections.abc import Callable

import torch
import torch.nn.functional as F

from ofmpnet import models
from ofmpnet.models.layers.resize import bilinear
from ofmpnet.models.layers.swin import PatchEmbed
from ofmpnet.models.swin import TemporalMix, _flow_features
from ofmpnet.timing import best_seconds


def _compare(ours: Callable[[], torch.Tensor], plain: Callable[[], torch.Tensor], repeat: int) -> dict[str, float]:
    difference = float((ours() - plain()).detach().abs().max())
    ours_s, plain_s = best_seconds(ours, repeat=repeat), best_seconds(plain, repeat=repeat)
    return {"ours_ms": 1e3 * ours_s, "plain_ms": 1e3 * plain_s, "speedup": plain_s / ours_s,
            "max_abs_difference": difference}


def _flow_speed(preset: str, repeat: int) -> dict[str, float]:
    size = 256 if preset == "paper" else 128
    flow = torch.randn(4, 2, size, size)

    def plain() -> torch.Tensor:
        return torch.cat((flow / 16, torch.log1p(torch.linalg.vector_norm(flow, dim=1, keepdim=True))), dim=1)

    return _compare(lambda: _flow_features(flow), plain, repeat)


def _temporal_mix(preset: str, repeat: int) -> dict[str, float | list[int]]:
    model = models.create("ofmpnet_swin_t", preset=preset)
    mix = next(module for module in model.modules() if isinstance(module, TemporalMix))
    k = model.feature_config.task.num_waypoints
    side = model.feature_config.task.grid_height_cells // 4  # the stride-4 decoder stage
    x = torch.randn(1, k, mix.conv.in_channels, side, side, requires_grad=True)

    def conv3d() -> torch.Tensor:
        return x + F.elu(mix.conv(x.transpose(1, 2))).transpose(1, 2)

    def backward(forward: Callable[[], torch.Tensor]) -> Callable[[], torch.Tensor]:
        def run() -> torch.Tensor:
            out = forward()
            out.sum().backward()
            return out.detach()
        return run

    shape = list(x.shape)
    return {"shape": shape, "forward": _compare(lambda: mix(x), conv3d, repeat),
            "forward_backward": _compare(backward(lambda: mix(x)), backward(conv3d), repeat)}


def _bilinear(repeat: int) -> dict[str, float]:
    x = torch.randn(8, 96, 64, 64)
    return _compare(lambda: bilinear(x, scale_factor=2),
                    lambda: F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False), repeat)


def _patch_embed(repeat: int) -> dict[str, float]:
    embed = PatchEmbed(22, 96, 4).eval()
    x = torch.randn(1, 22, 512, 512)

    def plain() -> torch.Tensor:
        return embed.norm(embed.proj(x).permute(0, 2, 3, 1))

    with torch.no_grad():
        return _compare(lambda: embed(x), plain, repeat)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper", choices=["paper", "small"])
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(json.dumps({
        "cpu": platform.processor() or platform.machine(), "threads": args.threads, "preset": args.preset,
        "torch": torch.__version__,
        "flow_speed": _flow_speed(args.preset, args.repeat),
        "temporal_mix": _temporal_mix(args.preset, args.repeat),
        "bilinear": _bilinear(args.repeat),
        "patch_embed": _patch_embed(args.repeat),
    }, indent=2))


if __name__ == "__main__":
    main()
