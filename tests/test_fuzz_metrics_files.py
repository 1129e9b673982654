"""Fuzzing `ofmpnet metrics`' inputs: the golden truth npz and a prediction npz, damaged in their bytes (cut,
flipped, replaced) or their arrays (dropped, renamed, retyped, reshaped, odd values). `metrics_of_files`
returns finite metrics or raises a MetricsError naming the file and the array; anything else fails."""

from __future__ import annotations

import io
import math
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fuzzing import FuzzOutcomes, byte_flips
from hypothesis import given, settings
from hypothesis import strategies as st

from ofmpnet.errors import MetricsError
from ofmpnet.metrics import metrics_of_files
from ofmpnet.task import TaskConfig

pytestmark = pytest.mark.usefixtures("one_thread")

TRUE_KEYS = [f"waypoint/vehicles/{name}" for name in
             ("observed_occupancy", "occluded_occupancy", "flow", "flow_origin_occupancy")]




class Arrays(dict):
    def __repr__(self) -> str:
        return f"Arrays({', '.join(f'{key}: {value.dtype}{list(value.shape)}' for key, value in self.items())})"


@pytest.fixture(scope="module")
def small_task(womd_dir) -> TaskConfig:
    return TaskConfig.load(womd_dir / "small_config.textproto")


@pytest.fixture(scope="module")
def truth_and_prediction(womd_dir) -> tuple[Arrays, Arrays]:
    """The small config's golden waypoint grids, and a prediction near them (blurred occupancy, shifted flow)."""
    with np.load(womd_dir / "golden" / "one_example_small_grids.npz") as grids:
        truth = Arrays({key: grids[key] for key in TRUE_KEYS})
    prediction = Arrays({
        "observed_occupancy": np.clip(0.8 * truth[TRUE_KEYS[0]] + 0.1, 0, 1).astype(np.float32),
        "occluded_occupancy": np.full_like(truth[TRUE_KEYS[1]], 0.05),
        "flow": (truth[TRUE_KEYS[2]] + 0.5).astype(np.float32),
    })
    return truth, prediction


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def score_or_refuse(truth: bytes, prediction: bytes, task: TaskConfig, outcomes: FuzzOutcomes,
                    test: str) -> dict[str, float] | None:
    """The metrics of the two files, finite, or None after a MetricsError that names one of them."""
    with tempfile.TemporaryDirectory() as folder:
        truth_path, prediction_path = Path(folder) / "truth.npz", Path(folder) / "pred.npz"
        truth_path.write_bytes(truth)
        prediction_path.write_bytes(prediction)
        try:
            metrics = metrics_of_files(truth_path, prediction_path, task)
        except MetricsError as error:
            message = str(error)
            assert str(truth_path) in message or str(prediction_path) in message, f"no file named: {message}"
            outcomes.count(test, "clear errors")
            return None
    assert all(math.isfinite(value) for value in metrics.values()), metrics
    outcomes.count(test, "scored")
    return metrics


def damaged_bytes(payload: bytes) -> st.SearchStrategy[bytes]:
    size = len(payload)

    return st.one_of(byte_flips(payload), st.integers(0, size - 1).map(lambda n: payload[:n]), st.binary(max_size=64),
                     st.just(b"PK\x05\x06" + bytes(18)))  # an empty zip


@pytest.fixture(scope="module")
def base_metrics(truth_and_prediction, small_task) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as folder:
        paths = [Path(folder) / "truth.npz", Path(folder) / "pred.npz"]
        for path, arrays in zip(paths, truth_and_prediction):
            path.write_bytes(npz_bytes(arrays))
        return metrics_of_files(*paths, small_task)


@pytest.fixture(scope="module")
def compressed_truth(truth_and_prediction) -> bytes:
    """The truth as `np.savez_compressed` writes it, so that flipped bits also reach the deflate stream."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **truth_and_prediction[0])
    return buffer.getvalue()


@settings(max_examples=60)
@given(data=st.data())
def test_npz_files_damaged_in_their_bytes(truth_and_prediction, compressed_truth, small_task, base_metrics,
                                          fuzz_outcomes, data):
    truth, prediction = npz_bytes(truth_and_prediction[0]), npz_bytes(truth_and_prediction[1])
    which = data.draw(st.sampled_from(["truth", "compressed truth", "prediction"]))
    if which == "prediction":
        prediction = data.draw(damaged_bytes(prediction))
    else:
        truth = data.draw(damaged_bytes(compressed_truth if which == "compressed truth" else truth))
    metrics = score_or_refuse(truth, prediction, small_task, fuzz_outcomes, "bytes")
    if metrics is not None:  # damage that every check let through must not have changed a value
        assert metrics == base_metrics, (metrics, base_metrics)


# The first of each list is an edit that still scores: hypothesis starts from and shrinks toward the first.
ODD_DTYPES = st.sampled_from([np.float64, np.float16, np.uint8, np.bool_, np.int64, np.complex64, np.str_, object,
                              "datetime64[s]"])
ODD_VALUES = st.sampled_from([0.5, 1.0, 0.0, 2.0, -1.0, math.nan, math.inf, -math.inf, 1e38, -3.4e38, 255.0])


def edit_arrays(arrays: dict[str, np.ndarray], data: st.DataObject) -> None:
    """One edit: an array dropped, renamed, retyped, reshaped, emptied or given odd values."""
    key = data.draw(st.sampled_from(sorted(arrays)))
    array = arrays[key]
    edit = data.draw(st.sampled_from(["values", "dtype", "shape", "values", "drop", "rename", "scalar", "empty"]))
    if edit == "drop":
        del arrays[key]
    elif edit == "rename":
        arrays[key.upper()] = arrays.pop(key)
    elif edit == "dtype":
        arrays[key] = array.astype(data.draw(ODD_DTYPES))
    elif edit == "shape":
        reshapes = {"batched": lambda: array[None], "twice batched": lambda: array[None, None],
                    "transposed": lambda: np.swapaxes(array, 1, 2), "cropped": lambda: array[:, :64],
                    "one waypoint": lambda: array[:1], "channel dropped": lambda: array[..., 0],
                    "channels doubled": lambda: np.concatenate([array, array], -1)}
        arrays[key] = reshapes[data.draw(st.sampled_from(sorted(reshapes)))]()
    elif edit == "values":
        array = array.copy()
        where = data.draw(st.sampled_from(["one", "all"]))
        array.reshape(-1)[: 1 if where == "one" else None] = data.draw(ODD_VALUES)
        arrays[key] = array
    elif edit == "scalar":
        arrays[key] = np.float32(0.5)
    else:
        arrays[key] = np.zeros((0,) + array.shape[1:], array.dtype)


@settings(max_examples=100)
@given(data=st.data())
def test_npz_files_damaged_in_their_arrays(truth_and_prediction, small_task, fuzz_outcomes, data):
    truth, prediction = (dict(arrays) for arrays in truth_and_prediction)
    for _ in range(data.draw(st.integers(1, 2))):
        edit_arrays(data.draw(st.sampled_from([prediction, truth])), data)
    score_or_refuse(npz_bytes(truth), npz_bytes(prediction), small_task, fuzz_outcomes, "arrays")


def test_the_undamaged_files_score(truth_and_prediction, small_task, fuzz_outcomes):
    """The base case of both fuzz tests scores, so that what they refuse is refused for the damage."""
    score_or_refuse(npz_bytes(truth_and_prediction[0]), npz_bytes(truth_and_prediction[1]), small_task, fuzz_outcomes,
                    "base")
    assert fuzz_outcomes["base"] == {"scored": 1}
    assert zipfile.is_zipfile(io.BytesIO(npz_bytes(truth_and_prediction[0])))
