"""The user-error root, as torchmetrics' `TorchMetricsUserError`: every error that bad input, a bad
config or a bad file causes derives from `OfmpnetError`, so that `ofmpnet` commands answer it in one
line while a bug (any other exception) shows its traceback.

This module imports nothing of the package: every layer may raise these. The data layer's errors
(`ofmpnet.data.errors.OfmpnetDataError` and its subclasses) carry the file and record at fault.
"""


class OfmpnetError(Exception):
    """Base of every error caused by the user's input rather than by a bug."""


class UsageError(OfmpnetError):
    """A command-line mistake that argparse cannot see: flags missing, or in conflict. `ofmpnet` answers it
    as argparse does (`parser.error`: usage line, exit status 2)."""


class ConfigError(OfmpnetError):
    """A config (task, run, loss, world) that is unreadable, unknown, or holds unknown or inconsistent
    values; also an unknown model, preset or grid key."""


class OutputExistsError(OfmpnetError):
    """An output folder that holds another run's outputs: refused, so that two runs never mix; the
    command's `--overwrite` (or `--resume`, for training) says what to do instead."""


class WriteError(OfmpnetError):
    """An output file that could not be written for want of room (disk full, file too large, quota); names
    the file. Nothing half-written is left behind."""


class WorkerError(OfmpnetError):
    """A DataLoader worker process that died (killed, or out of memory): the samples it held are lost."""


class CheckpointError(OfmpnetError):
    """A checkpoint file that cannot be read or does not fit the model it is loaded into."""


class MetricsError(OfmpnetError):
    """Predictions or truth grids that the metrics cannot score: missing keys, wrong shapes, values
    out of range, non-finite values."""


class SubmissionError(OfmpnetError):
    """Submission shards or an archive that the challenge server would refuse."""


class EvaluationError(OfmpnetError):
    """Nothing to evaluate, or models and a config that cannot share one table."""


class NoScenesError(EvaluationError, SubmissionError, ConfigError):
    """A selection of scenes that holds none: data without a readable scene, or listed scenario ids that the
    data lacks, all of them (`ofmpnet evaluate`, `predict` and `visualize` alike; it is each one's error class
    of before, so that an `except` of those still catches it)."""


class ExportError(OfmpnetError):
    """An ONNX export that cannot be made or checked: its optional packages missing (`pip install
    'ofmpnet[onnx]'`), or an exported graph that ONNX Runtime runs apart from the model."""
