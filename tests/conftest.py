"""Shared fixtures: the real WOMD samples and golden reference outputs in ../shared/data/womd, a simulated
data set, simulated worlds and a small checkpoint."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest
from fuzzing import FuzzOutcomes
from hypothesis import HealthCheck, settings

if TYPE_CHECKING:
    from ofmpnet.data import Scene
    from ofmpnet.sim.world import World

WOMD_DIR = Path(
    os.environ.get("OFMPNET_WOMD_SAMPLES", Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "womd")
).resolve()

# Hypothesis draws the same examples on every run of the suite (`ci`, the default), so that a test passes or
# fails for the code, never for the draw; `make fuzz` explores with fresh random examples (`explore`), keeps
# what fails in .hypothesis/ and replays it first next time. A failure found there becomes a fixed example
# (`@example`) or a fix before it lands. `HYPOTHESIS_PROFILE=explore pytest ...` does the same for any test.
settings.register_profile("ci", derandomize=True, database=None, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", derandomize=False, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# A suite started in the background of a shell without job control inherits SIGINT ignored, and so would
# every command it runs; the interrupt tests need Ctrl-C as a terminal delivers it. A handler set here is
# reset to the default in each process the tests start, where Python installs its own.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist (`make test`), each worker takes its share of the cores for torch's threads and its
    subprocesses': two workers of two threads each on 2 cores spin against each other (a clean clone's tests
    took 18 min 46 s so, 11 min 03 s with one thread each)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers:
        import torch

        threads = max(1, len(os.sched_getaffinity(0)) // workers)
        os.environ["OMP_NUM_THREADS"] = str(threads)
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def fuzz_outcomes(request: pytest.FixtureRequest) -> Iterator[FuzzOutcomes]:
    outcomes = FuzzOutcomes()
    yield outcomes
    for test, counts in outcomes.counts.items():
        ended = ", ".join(f"{number} {outcome}" for outcome, number in counts.items())
        print(f"\n{request.module.__name__} {test}: {ended}, 0 failures")


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One intra-op thread for a test module (`pytestmark = pytest.mark.usefixtures("one_thread")`): on a
    shared 2-core machine, two threads spin against other processes."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def two_gloo_workers(tmp_path: Path) -> Callable[[str], list[dict]]:
    """Runs a worker script template in 2 processes (one thread each) and returns each rank's printed JSON.
    The template gets `{tests}` (this folder, for importing test modules) and `{store}` (a file store for
    `init_process_group("gloo", init_method=store, rank=int(sys.argv[1]), world_size=2)`)."""
    def run(template: str) -> list[dict]:
        script = tmp_path / "worker.py"
        script.write_text(template.format(tests=str(Path(__file__).parent), store=f"file://{tmp_path / 'store'}"))
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        workers = [subprocess.Popen([sys.executable, str(script), str(rank)], stdout=subprocess.PIPE, env=env,
                                    text=True) for rank in range(2)]
        outputs = [worker.communicate(timeout=300)[0] for worker in workers]
        assert [worker.returncode for worker in workers] == [0, 0]
        return [json.loads(output) for output in outputs]

    return run


@pytest.fixture
def free_port() -> int:
    """A TCP port free on 127.0.0.1 now, for a torchrun rendezvous: a fixed one can still be held by an earlier
    run's socket (TIME_WAIT) or by a test running beside it, and torchrun then fails with EADDRINUSE."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="session")
def womd_dir() -> Path:
    """The folder of real WOMD samples; tests that need it skip, saying why, when it is absent."""
    if not (WOMD_DIR / "golden").is_dir():
        pytest.skip(f"real WOMD samples not found at {WOMD_DIR} (set OFMPNET_WOMD_SAMPLES)")
    return WOMD_DIR


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small simulated data set in WOMD's layout: tf_example/{training,validation,testing}, 2 shards of
    6 scenes per split (seed 3)."""
    from ofmpnet.sim.writer import write_dataset

    out = tmp_path_factory.mktemp("sim") / "dataset"
    write_dataset(out, seed=3, num_scenes=6, shards=2)
    return out


@pytest.fixture(scope="session")
def small_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint in `ofmpnet train`'s layout of an untrained small `ofmpnet_swin_t` (seeded weights)."""
    import torch

    from ofmpnet import models

    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small")
    path = tmp_path_factory.mktemp("checkpoint") / "small.ckpt"
    torch.save({"state_dict": {f"model.{key}": value for key, value in model.state_dict().items()},
                "hyper_parameters": {"model": {"name": "ofmpnet_swin_t", "preset": "small", "overrides": {}}}}, path)
    return path


@pytest.fixture(scope="session")
def sim_worlds() -> list[tuple[Scene, World]]:
    """Simulated (scene, world) pairs: 8 of the default recipe, 6 of junctions only (signals and stop signs)."""
    from ofmpnet.sim.world import RECIPES, generate_worlds

    pairs = list(generate_worlds(5, "training", range(8), RECIPES["default"]))
    return pairs + list(generate_worlds(6, "training", range(6), RECIPES["junctions"]))
