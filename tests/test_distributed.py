"""ofmpnet.distributed: the process group answers once there is one; before, the launcher's environment
(torchrun, SLURM, Lightning's children); a stray WORLD_SIZE never gives a lone process a share of the data."""

from __future__ import annotations

import pytest
import torch
import torch.distributed as dist

from ofmpnet.distributed import (
    collective_device,
    is_first_process,
    launched_world_size,
    local_rank,
    rank_and_world_size,
    torchrun_world_size,
)

LAUNCHER_KEYS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "NODE_RANK", "SLURM_PROCID", "SLURM_NTASKS")


@pytest.fixture
def bare_environment(monkeypatch: pytest.MonkeyPatch) -> pytest.MonkeyPatch:
    for key in LAUNCHER_KEYS:
        monkeypatch.delenv(key, raising=False)
    return monkeypatch


def test_a_lone_process_is_rank_0_of_1(bare_environment):
    assert rank_and_world_size() == (0, 1) and launched_world_size() == 1 and local_rank() == 0
    assert is_first_process()


@pytest.mark.parametrize("environment, world_size, first", [
    ({"RANK": "2", "WORLD_SIZE": "4", "LOCAL_RANK": "0"}, 4, False),  # torchrun, first on its node
    ({"RANK": "0", "WORLD_SIZE": "4", "LOCAL_RANK": "0"}, 4, True),
    ({"SLURM_PROCID": "1", "SLURM_NTASKS": "3"}, 3, False),
    ({"SLURM_PROCID": "0", "SLURM_NTASKS": "3"}, 3, True),
    ({"LOCAL_RANK": "1", "NODE_RANK": "0", "WORLD_SIZE": "2"}, 2, False),  # Lightning's child: no RANK
    ({"LOCAL_RANK": "0", "NODE_RANK": "1", "WORLD_SIZE": "4"}, 4, False),
    # Lightning's own children inside an interactive SLURM job: they inherit SLURM_PROCID 0
    ({"LOCAL_RANK": "1", "NODE_RANK": "0", "WORLD_SIZE": "2", "SLURM_PROCID": "0", "SLURM_NTASKS": "1"}, 2, False),
])
def test_before_a_group_the_launcher_says(bare_environment, environment, world_size, first):
    for key, value in environment.items():
        bare_environment.setenv(key, value)
    assert launched_world_size() == world_size and is_first_process() is first
    assert torchrun_world_size() == (world_size if "WORLD_SIZE" in environment else 1)
    assert rank_and_world_size() == (0, 1)  # no group: no share of the data


def test_a_group_answers_once_initialised(bare_environment):
    bare_environment.setenv("RANK", "3")  # the group, not the environment, decides
    dist.init_process_group("gloo", store=dist.HashStore(), rank=0, world_size=1)
    try:
        assert rank_and_world_size() == (0, 1) and is_first_process()
        assert collective_device() == torch.device("cpu")
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("task", ["0", "2"])
def test_a_command_in_a_slurm_job_of_several_tasks_without_torchrun_is_one_whole_process(
    bare_environment, tmp_path, capsys, sim_dataset, task
):
    """Every task of `srun -n3 ofmpnet evaluate ...` (no torchrun) is a process of its own: it scores every
    scene, prints the table and writes --out, whatever its SLURM_PROCID."""
    import json

    from ofmpnet.cli import main

    bare_environment.setenv("SLURM_NTASKS", "3")
    bare_environment.setenv("SLURM_PROCID", task)
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    assert main(["evaluate", "--model", "cv", "--preset", "small", "--data", data, "--quiet",
                 "--out", str(tmp_path)]) == 0
    assert "| cv |" in capsys.readouterr().out
    row, = json.loads((tmp_path / "metrics.json").read_text())
    assert row["processes"] == 1 and row["num_scenes"] == 6
