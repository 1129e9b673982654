"""Fuzzing checkpoints: a real one (`ofmpnet train`'s layout) truncated, bit-flipped, another model's, with
tensors of the wrong shape, dtype or values, with its model entry damaged, or holding a pickled foreign class.
`load_model` returns a model with finite weights or raises a CheckpointError naming the file; anything else
fails."""

from __future__ import annotations

import argparse
import datetime
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from fuzzing import FuzzOutcomes, byte_flips
from hypothesis import given, settings
from hypothesis import strategies as st

from ofmpnet import models
from ofmpnet.errors import CheckpointError
from ofmpnet.inference import load_model

pytestmark = pytest.mark.usefixtures("one_thread")




class CheckpointBytes(bytes):
    def __repr__(self) -> str:
        return f"CheckpointBytes({len(self)} bytes)"


@pytest.fixture(scope="module")
def checkpoint_bytes(small_checkpoint) -> CheckpointBytes:
    return CheckpointBytes(small_checkpoint.read_bytes())


@pytest.fixture(scope="module")
def other_model_state() -> dict[str, torch.Tensor]:
    """The weights of another small model, under the trainer's prefix."""
    torch.manual_seed(1)
    return {f"model.{key}": value for key, value in models.create("ofmpnet_unext", preset="small").state_dict().items()}


class Foreign:
    """A class no checkpoint may hold (reading one must not import and call it)."""


def load_or_refuse(write, outcomes: FuzzOutcomes, test: str) -> dict[str, torch.Tensor] | None:
    """Writes a checkpoint with `write(path)` and loads it with `load_model`; returns the loaded weights."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "fuzzed.ckpt"
        write(path)
        try:
            model = load_model(path)
        except CheckpointError as error:
            assert str(path) in str(error), f"the error does not name the file: {error}"
            outcomes.count(test, "clear errors")
            return None
    weights = model.state_dict()
    for name, tensor in weights.items():
        assert not tensor.is_floating_point() or torch.isfinite(tensor).all(), f"{name} is not finite"
    outcomes.count(test, "loaded")
    return weights


@settings(max_examples=60)
@given(data=st.data())
def test_checkpoints_damaged_in_their_bytes(small_checkpoint, checkpoint_bytes, fuzz_outcomes, data):
    size = len(checkpoint_bytes)

    payload = data.draw(st.one_of(
        byte_flips(checkpoint_bytes, 8),
        st.integers(0, size - 1).map(lambda n: checkpoint_bytes[:n]),
        st.tuples(st.integers(0, size), st.binary(min_size=1, max_size=64)).map(
            lambda t: checkpoint_bytes[: t[0]] + t[1] + checkpoint_bytes[t[0]:]),
    ))
    weights = load_or_refuse(lambda path: path.write_bytes(payload), fuzz_outcomes, "bytes")
    if weights is not None:  # the damage missed the content (a timestamp, say): the weights are the same
        original = load_model(small_checkpoint).state_dict()
        assert all(torch.equal(weights[name], tensor) for name, tensor in original.items())


ODD_VALUES = st.sampled_from([None, 3, -1.5, "weights", b"\x00", [1, 2], (), {}, {"a": 1}, True])
DTYPES = st.sampled_from([torch.float64, torch.float16, torch.bfloat16, torch.int64, torch.uint8, torch.bool,
                          torch.complex64])


def edit_content(checkpoint: dict, other_state: dict, data: st.DataObject) -> None:
    """One edit of a checkpoint's content: a tensor reshaped, retyped or made non-finite, a weight replaced,
    removed or added, the state dict swapped for another model's or for a non-dict, the model entry damaged,
    or a foreign object pickled in."""
    state = checkpoint["state_dict"]
    spec = checkpoint["hyper_parameters"]["model"]
    key = data.draw(st.sampled_from(sorted(state)))
    edit = data.draw(st.sampled_from(["shape", "dtype", "values", "value", "missing", "extra", "state", "keys",
                                      "other", "hyper_parameters", "model", "name", "preset", "overrides", "foreign"]))
    if edit == "shape":
        tensor = state[key]
        reshapes = {"flat": tensor.flatten, "sliced": lambda: tensor[..., :1],
                    "doubled": lambda: torch.cat([tensor] * 2), "batched": lambda: tensor[None]}
        state[key] = reshapes[data.draw(st.sampled_from(sorted(reshapes)))]()
    elif edit == "dtype":
        state[key] = state[key].to(data.draw(DTYPES))
    elif edit == "values":
        state[key] = state[key].float().clone()
        state[key].view(-1)[0] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, 0.0]))
    elif edit == "value":
        state[key] = data.draw(ODD_VALUES)
    elif edit == "missing":
        del state[key]
    elif edit == "extra":
        state[data.draw(st.sampled_from(["model.extra.weight", "extra", key + "x"]))] = torch.zeros(2)
    elif edit == "state":
        checkpoint["state_dict"] = data.draw(ODD_VALUES)
    elif edit == "keys":
        state[data.draw(st.sampled_from([0, -1, 7]))] = state.pop(key)
    elif edit == "other":
        checkpoint["state_dict"] = dict(other_state)
    elif edit == "hyper_parameters":
        checkpoint["hyper_parameters"] = data.draw(ODD_VALUES)
    elif edit == "model":
        checkpoint["hyper_parameters"]["model"] = data.draw(ODD_VALUES)
    elif edit == "name":
        spec["name"] = data.draw(st.sampled_from(["ofmpnet_unext", "cv", "no_such_model", "", 3, None]))
    elif edit == "preset":
        spec["preset"] = data.draw(st.sampled_from(["paper", "tiny", "", 3, None, ["small"]]))
    elif edit == "overrides":
        spec["overrides"] = data.draw(st.one_of(ODD_VALUES, st.sampled_from([
            {"no_such_option": 1}, {"embed_dim": "wide"}, {"embed_dim": -4}, {"depths": None}, {3: 4}])))
    else:
        checkpoint[data.draw(st.sampled_from(["state_dict", "extra"]))] = data.draw(st.sampled_from([
            Foreign(), Path("x"), argparse.Namespace(a=1), datetime.date(2024, 1, 1), np.zeros(3)]))


@settings(max_examples=80)
@given(data=st.data())
def test_checkpoints_damaged_in_their_content(small_checkpoint, other_model_state, fuzz_outcomes, data):
    checkpoint = torch.load(small_checkpoint, weights_only=True)
    edit_content(checkpoint, other_model_state, data)
    load_or_refuse(lambda path: torch.save(checkpoint, path), fuzz_outcomes, "content")
