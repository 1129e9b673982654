"""Which process this is, in one place for every layer: its rank and the number of processes.

Two sources, for two moments:
- a process group, once one is initialised (torchrun's processes after `process_group`, Lightning's DDP):
  `rank_and_world_size`, which is (0, 1) without one, so that a stray `WORLD_SIZE` in the environment never
  makes a lone process score a share of the data;
- the launcher's environment, before a group exists (deciding to start one, or which process clears a run
  folder before Lightning launches): `torchrun_world_size`, `launched_world_size`, `local_rank` and
  `is_first_process`.

`collective_device` is where a tensor must be for the group's collectives.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def rank_and_world_size() -> tuple[int, int]:
    """This process's rank and the number of processes of the initialised process group, else (0, 1)."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def torchrun_world_size() -> int:
    """The number of processes torchrun started (WORLD_SIZE, which it sets with RANK and the rendezvous
    address), else 1: what a command needs to join them in a process group. SLURM's task count alone is no
    such launch: one `ofmpnet evaluate` in an `sbatch --ntasks=4` job is one process."""
    return int(os.environ.get("WORLD_SIZE", 1))


def launched_world_size() -> int:
    """The number of processes a launcher started: torchrun's (and Lightning's) WORLD_SIZE where above 1,
    else SLURM's SLURM_NTASKS, else 1. (Where Lightning ignores SLURM, in an interactive job, it launches
    its own children and sets WORLD_SIZE in them.)"""
    torchrun = torchrun_world_size()
    return torchrun if torchrun > 1 else int(os.environ.get("SLURM_NTASKS", 1))


def local_rank() -> int:
    """This process's index on its node, as the launcher set LOCAL_RANK (0 alone)."""
    return int(os.environ.get("LOCAL_RANK", 0))


def is_first_process() -> bool:
    """Whether this is the first process of the run: rank 0 of the process group where one is initialised,
    else as the launcher says: torchrun's RANK; Lightning's children's LOCAL_RANK and NODE_RANK, which it
    sets without RANK (and which win over a SLURM_PROCID they inherit, where Lightning launches its own
    children inside a SLURM job); SLURM's SLURM_PROCID."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank() == 0
    if "RANK" in os.environ:
        return int(os.environ["RANK"]) == 0
    if "LOCAL_RANK" in os.environ:
        return int(os.environ.get("NODE_RANK", 0)) == 0 and local_rank() == 0
    return int(os.environ.get("SLURM_PROCID", 0)) == 0


def collective_device() -> torch.device:
    """Where a tensor must be for the initialised group's collectives: this process's GPU under nccl, else the
    CPU (gloo)."""
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
