"""The fields that lay a training run out over processes and machines (torchrun's flags), defined once for every
training config that can run data-parallel, and the checks they share."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

MAX_PROCESSES = 1024  # per machine, and machines
# Fields that say how a run is carried out (where, over how many processes, how often it checkpoints), not what it
# trains: a run may go on with other values (`resume_job_id`).
EXECUTION_FIELDS = frozenset(
    {"device", "nproc_per_node", "nnodes", "master_addr", "master_port", "checkpoint_every", "resume_job_id"}
)

ProcessesPerMachine = Annotated[
    int,
    Field(
        ge=1,
        le=MAX_PROCESSES,
        description="Training processes on each machine (torchrun's --nproc-per-node), one per GPU; more than one "
        "process in all trains data-parallel under torch.distributed, rank 0 writing.",
    ),
]
Machines = Annotated[
    int,
    Field(
        ge=1,
        le=MAX_PROCESSES,
        description="Machines taking part (torchrun's --nnodes); the job runs on the first (node rank 0) and the "
        "others join with `vmc train ... --node-rank R`.",
    ),
]
MasterAddr = Annotated[
    str | None,
    Field(
        min_length=1,
        max_length=255,
        pattern=r"^[A-Za-z0-9.:_-]+$",
        description="Address of the job's machine that the other machines reach (needed with nnodes > 1).",
    ),
]
MasterPort = Annotated[
    int, Field(ge=1, le=65535, description="Port of the rendezvous on master_addr (with nnodes > 1).")
]


def check_batch_split(batch_size: int, nproc_per_node: int, nnodes: int, unit: str) -> None:
    """Each process takes an equal share of a step's `unit`s (pairs, frames, windows)."""
    world_size = nproc_per_node * nnodes
    if batch_size % world_size:
        raise ValueError(
            f"batch_size {batch_size} is not divisible by the world size {world_size} (nproc_per_node "
            f"{nproc_per_node} x nnodes {nnodes}): each process takes batch_size / world size of a step's {unit}, so "
            f"give a multiple of {world_size}"
        )


def check_machines(nnodes: int, master_addr: str | None) -> None:
    """Machines beyond the first need the first one's address."""
    if nnodes > 1 and master_addr is None:
        raise ValueError(f"nnodes {nnodes} needs master_addr: the address of the job's machine the others reach")
