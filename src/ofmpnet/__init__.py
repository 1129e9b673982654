"""ofmpnet: occupancy and flow prediction on Waymo's grids, in PyTorch, without TensorFlow.

The data flows one way: each layer imports only from the layers before it in this list
(`tests/test_layering.py` checks it).

    errors, configs, task, checkpoint
                          OfmpnetError and its kinds; the built-in configs by name; TaskConfig (grid,
                          waypoints); safe checkpoint files
    data/                 WOMD records <-> Scene; SceneShards splits record files over workers and ranks
    grids/                Scene -> Waymo's exact ground-truth grids
    extrapolation, sim/   constant-velocity extrapolation of Scenes (the floor to beat); a synthetic world
    model_inputs, features
                          ModelInputs, the one input of every model, and its sizes (all that models
                          import); the builder Scene -> ModelInputs
    samples               Scene -> Batch (inputs and Targets): SampleBuilder, SampleCache, collate
    models/               the zoo: registry, families, blocks in layers/; ModelInputs -> [B, K, 4, H, W]
    losses, metrics/      the training loss and its terms (LOSS_TERMS); Waymo's challenge metrics: a
                          functional kernel, the registry METRICS (what each means), MetricsAccumulator
    inference, export     models by name or from a checkpoint, and their predictions as grids; ONNX export
                          checked in ONNX Runtime
    evaluate, submission/, viz
                          tables of models beside each other; challenge submissions; pictures
    run_config, training/ a training run: its typed YAML; Lightning around the model (the module, data,
                          callbacks, checkpoints and trainer)
    commands/, cli        one module per `ofmpnet` subcommand, and the entry point that answers errors

`atomic` (files written atomically), `distributed` (this process's rank and the world size, in one
place), `timing` (the timer of the best-of-N speed figures), `signals` (SIGINT and SIGTERM as exceptions, or
deferred to a step's end), `registry` (the ordered registry of metrics and loss terms, where an extension
joins in one line: docs/extending.md) and `reference_math` (TensorFlow's float32 sine and cosine) serve every
layer; `protos/` holds the generated Waymo protobuf modules.
"""

from importlib.metadata import PackageNotFoundError as _NotInstalled
from importlib.metadata import version as _version

try:
    __version__ = _version("ofmpnet")  # the one place of the version is pyproject.toml
except _NotInstalled:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
