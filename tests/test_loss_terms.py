"""A loss term of one's own is one entry: registering it here, in this file alone, puts it in the loss's
terms and total at the weight a run config gives it (`loss.term_weights`), and under DDP its sums are the
global batch's through the one reduction every term shares (`ClassBatch.global_sum`)."""

from __future__ import annotations

import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from ofmpnet.errors import ConfigError
from ofmpnet.losses import LOSS_TERMS, ClassBatch, LossConfig, LossTerm, OccupancyFlowLoss
from ofmpnet.run_config import load_run_config
from ofmpnet.samples import Targets

B, K, H, W = 4, 8, 16, 16
NAME = "observed_l1"


def _observed_l1(batch: ClassBatch) -> torch.Tensor:
    """The mean absolute error of the observed-occupancy probabilities, over the global batch's cells."""
    error = (torch.sigmoid(batch.output[:, :, 0]) - batch.targets.observed).abs().sum()
    cells = torch.tensor(float(batch.targets.observed.numel()))
    total, count = batch.global_sum(torch.stack([error, cells])).unbind()
    return total / count


OBSERVED_L1 = LossTerm(NAME, _observed_l1)


def register() -> None:
    LOSS_TERMS.register(OBSERVED_L1)


@pytest.fixture
def observed_l1() -> Iterator[LossTerm]:
    register()
    try:
        yield OBSERVED_L1
    finally:
        LOSS_TERMS.unregister(NAME)


def batch(seed: int = 0) -> tuple[torch.Tensor, Targets]:
    """An output [B, K, 4, H, W] and sparse targets, seeded; the even scenes busier than the odd ones."""
    generator = torch.Generator().manual_seed(seed)
    density = torch.tensor([0.3, 0.05] * (B // 2))[:, None, None, None]
    observed = (torch.rand(B, K, H, W, generator=generator) < density).float()
    occluded = torch.zeros(B, K, H, W)
    flow = torch.randn(B, K, 2, H, W, generator=generator) * observed[:, :, None]
    return torch.randn(B, K, 4, H, W, generator=generator), Targets(observed, occluded, observed.clone(), flow)


def test_a_registered_term_joins_the_loss_at_its_configured_weight(observed_l1: LossTerm) -> None:
    output, targets = batch()
    plain = OccupancyFlowLoss()(output, targets)
    terms = OccupancyFlowLoss(LossConfig(term_weights={NAME: 2.5}))(output, targets)
    expected = 2.5 * (torch.sigmoid(output[:, :, 0]) - targets.observed).abs().mean()
    torch.testing.assert_close(terms[NAME], expected)
    assert list(terms) == [*list(plain)[:-1], NAME, "total"]  # after the built-in terms, before the total
    torch.testing.assert_close(terms["total"], plain["total"] + expected)
    assert NAME not in OccupancyFlowLoss(LossConfig(term_weights={NAME: 0}))(output, targets)  # off at 0
    assert NAME not in plain  # a term of one's own is off until a config weighs it


def test_term_weights_in_a_run_config_name_the_registered_terms(observed_l1: LossTerm, tmp_path: Path) -> None:
    config = tmp_path / "run.yaml"
    config.write_text("extends: small/ofmpnet_swin_t\nloss:\n  term_weights:\n    observed_l1: 0.5\n")
    assert load_run_config(config).loss.weight(observed_l1) == 0.5
    assert load_run_config(config, ["loss.term_weights.observed_l1=1e-4"]).loss.weight(observed_l1) == 1e-4
    config.write_text("extends: small/ofmpnet_swin_t\nloss:\n  term_weights:\n    observed_l2: 0.5\n")
    with pytest.raises(ConfigError, match=r"run.yaml.*loss\.term_weights\.observed_l2.*observed_l1"):
        load_run_config(config)
    with pytest.raises(ConfigError, match=r"term_weights\.observed_l1' must be a number in \[0, 1e6\]"):
        LossConfig(term_weights={NAME: -1.0})
    with pytest.raises(ConfigError, match="term_weights.observed.*registered loss term of one's own"):
        LossConfig(term_weights={"observed": 1.0})  # a built-in term's weight is its own field
    with pytest.raises(ConfigError, match="loss term named 'flow' is registered already"):
        LOSS_TERMS.register(LossTerm("flow", _observed_l1))
    with pytest.raises(ConfigError, match="'total' is a reserved name"):
        LOSS_TERMS.register(LossTerm("total", _observed_l1))


_DDP_WORKER = textwrap.dedent("""
    import json, os, sys
    import torch.distributed as dist
    sys.path.insert(0, {tests!r})
    from test_loss_terms import NAME, batch, register
    from ofmpnet.losses import LossConfig, OccupancyFlowLoss
    register()
    rank = int(sys.argv[1])
    dist.init_process_group("gloo", init_method={store!r}, rank=rank, world_size=2)
    output, targets = batch()
    loss = OccupancyFlowLoss(LossConfig(term_weights={{NAME: 1.0}}))
    mine = targets.map(lambda tensor: tensor[rank::2])
    print(json.dumps({{over: loss(output[rank::2], mine, over_ranks=over)[NAME].item() for over in (True, False)}}))
    dist.barrier()  # both ranks done before either tears gloo down (a peer gone mid-teardown aborts the other)
    dist.destroy_process_group()
    sys.stdout.flush()
    os._exit(0)  # the results are out; torch's own teardown at exit aborted a rank now and then (gloo threads)
""")


def test_under_ddp_a_registered_term_is_the_global_batchs(two_gloo_workers) -> None:
    output, targets = batch()
    expected = (torch.sigmoid(output[:, :, 0]) - targets.observed).abs().mean().item()
    ranks = two_gloo_workers(_DDP_WORKER)
    for rank in ranks:
        assert rank["true"] == pytest.approx(expected, rel=1e-6)
    assert ranks[0]["false"] != pytest.approx(ranks[1]["false"], rel=1e-3)  # each rank's own half
