"""Every registered model, in the manner of timm's model tests, at the `small` preset: the one model check
of `conftest.py` (forward and backward on example inputs, output shape, dtype and finiteness, a non-zero
gradient for every trainable parameter, determinism in eval mode), learning on a fixed batch of a simulated
scene; and the `ofmpnet models` table."""

from __future__ import annotations

import json

import pytest
import torch

from ofmpnet import models
from ofmpnet.cli import main
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.errors import ConfigError
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.model_inputs import vehicle_output
from ofmpnet.models.registry import count_parameters
from ofmpnet.samples import build_sample

MODELS = models.list_models()
pytestmark = pytest.mark.usefixtures("one_thread")


def _build(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return models.create(name, preset="small")


def _skip_if_parameter_free(model: torch.nn.Module) -> None:
    if count_parameters(model) == 0:
        pytest.skip("a parameter-free baseline: nothing to train")


def test_registry_lists_the_issue_models():
    """The paper's rows (Swin-T, LSTM, CA-LSTM, ULSTM, ULSTM-H, R2AttU, UNext-H, UNext), OFPNet's separate-heads
    R2AttU and the five parameter-free baselines; no Swin-T-LSTM (the paper has no such row)."""
    expected = {"ofmpnet_swin_t", "ofmpnet_lstm", "ofmpnet_ca_lstm", "ofmpnet_ulstm", "ofmpnet_ulstm_h",
                "ofmpnet_r2attu", "ofmpnet_r2attu_h", "ofmpnet_unext_h", "ofmpnet_unext", "cv", "cv_halo", "cv_lanes",
                "cv_follow", "cv_grid"}
    assert set(MODELS) == expected


@pytest.mark.parametrize("name", MODELS)
def test_passes_the_model_check(name, check_model):
    """The one per-model check (`conftest._check_model`): shape, float32, finite, a finite non-zero gradient
    on every trainable parameter, determinism in eval mode."""
    check_model(_build(name))


@pytest.fixture(scope="module")
def simulated_batch():
    """A random WOMD-schema scene as (ModelInputs, Targets) at the small preset's sizes."""
    config = models.create("ofmpnet_swin_t", preset="small").feature_config
    scenes = [random_scene(3, num_slots=48, num_roadgraph_points=2000)]
    batch = build_sample(scenes, config)
    return config, batch.inputs, batch.targets


@pytest.mark.parametrize("name", MODELS)
def test_learns_on_a_fixed_batch(name, simulated_batch):
    """25 Adam steps cut the loss by a fifth (the acceptance run: 200 steps, by half)."""
    config, inputs, targets = simulated_batch
    model = _build(name)
    _skip_if_parameter_free(model)
    assert model.feature_config == config
    loss = OccupancyFlowLoss()
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(25):
        total = loss(model(inputs), targets)["total"]
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        history.append(total.item())
    assert all(torch.isfinite(torch.tensor(history)))
    assert min(history[-3:]) < 0.8 * history[0], history


ALL_CLASSES = ("vehicles", "pedestrians", "cyclists")
LEARNED = [name for name in MODELS if not name.startswith("cv")]
# The state dict of each model at the small preset before models took `output_classes` (entries, elements),
# with the road map's two lane-direction channels since.
STATE_AT_SMALL = {
    "ofmpnet_ca_lstm": (216, 2072776), "ofmpnet_lstm": (212, 2039496), "ofmpnet_r2attu": (224, 2473306),
    "ofmpnet_r2attu_h": (260, 2478175), "ofmpnet_swin_t": (216, 1523944), "ofmpnet_ulstm": (108, 1794529),
    "ofmpnet_ulstm_h": (122, 1799267), "ofmpnet_unext": (98, 612248), "ofmpnet_unext_h": (112, 616986),
}


def _reached(model: torch.nn.Module, output: torch.Tensor) -> set[str]:
    """The parameters that a random projection of `output` gives a non-zero gradient."""
    model.zero_grad()
    generator = torch.Generator().manual_seed(1)
    (output * torch.randn(output.shape, generator=generator)).sum().backward(retain_graph=True)
    return {name for name, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}


@pytest.mark.parametrize("name", LEARNED)
def test_predicts_every_class_asked_for_and_the_vehicles_as_before(name, check_model):
    """`output_classes` of all three: [B, K, 12, H, W] passing the model check, the vehicles' channels 0..3
    reached by the parameters that reach a default model's output; the default keeps its state dict (as
    before the option: entries and elements) and the 3-class model has the same entries."""
    default = _build(name)
    torch.manual_seed(0)
    model = models.create(name, preset="small", output_classes=list(ALL_CLASSES))
    assert default.output_classes == ("vehicles",) and model.output_classes == ALL_CLASSES
    state = default.state_dict()
    assert (len(state), sum(value.numel() for value in state.values())) == STATE_AT_SMALL[name]
    assert model.state_dict().keys() == state.keys()
    out = check_model(model, batch_size=1)
    assert out.shape[2] == 12
    model.train(), default.train()
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(0))
    out = model(inputs)
    assert _reached(model, vehicle_output(out)) == _reached(default, default(inputs))


def test_the_skips_act_on_the_vehicles_alone():
    """Swin-T's present and extrapolated skips add to the vehicles' channels: the other classes' are the
    decoder's alone, untouched by the skip's parameters."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, extrapolated_skip=True,
                          output_classes=list(ALL_CLASSES))
    out = model(model.example_inputs(1, generator=torch.Generator().manual_seed(0)))
    skip = {f"present.{name}" for name, _ in model.present.named_parameters()}
    assert skip <= _reached(model, vehicle_output(out))
    assert not skip & _reached(model, out[:, :, 4:])


def test_learned_models_refuse_classes_out_of_order():
    with pytest.raises(ConfigError, match="output_classes"):
        models.create("ofmpnet_unext", preset="small", output_classes=["pedestrians", "vehicles"])


def test_models_command_table(capsys):
    names = ["ofmpnet_swin_t", "cv"]
    assert main(["models", *names, "--preset", "small", "--repeat", "0", "--json"]) == 0
    cards = json.loads(capsys.readouterr().out)
    assert [card["model"] for card in cards] == names
    for card in cards:
        assert card["params"] == count_parameters(models.create(card["model"], preset="small"))
        assert card["grid"] == "128x128" and card["latency_ms"] is None
    assert cards[0]["macs"] > 10**9
    assert main(["models", "cv", "--preset", "small", "--repeat", "1", "--threads", "1"]) == 0
    header, row = capsys.readouterr().out.splitlines()
    assert header.split()[:4] == ["model", "grid", "params", "(M)"] and row.split()[:3] == ["cv", "128x128", "0.00"]
