"""Distributed helpers: the backend table per device type, ranks from launcher variables, deterministic mode.

Ranks are read from the variables the launchers set, first match wins (the same lists as
accelerate): torchrun / ``accelerate launch`` / deepspeed set ``RANK``, ``LOCAL_RANK``,
``WORLD_SIZE``, ``LOCAL_WORLD_SIZE``; Open MPI sets ``OMPI_COMM_WORLD_*``; MPICH / Intel MPI
set ``PMI_RANK``, ``PMI_SIZE``, ``MPI_LOCALRANKID``; MVAPICH sets ``MV2_COMM_WORLD_*``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass

BACKENDS = {"npu": "hccl", "cuda": "nccl", "cpu": "gloo"}  # device type -> torch.distributed backend
# (devices.resolve.dist_backend maps a device spec: it needs the resolver, one floor up)
RANK_VARS = ("RANK", "PMI_RANK", "OMPI_COMM_WORLD_RANK", "MV2_COMM_WORLD_RANK")
LOCAL_RANK_VARS = ("LOCAL_RANK", "MPI_LOCALRANKID", "OMPI_COMM_WORLD_LOCAL_RANK", "MV2_COMM_WORLD_LOCAL_RANK")
WORLD_SIZE_VARS = ("WORLD_SIZE", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")
LOCAL_WORLD_SIZE_VARS = ("LOCAL_WORLD_SIZE", "MPI_LOCALNRANKS", "OMPI_COMM_WORLD_LOCAL_SIZE",
                         "MV2_COMM_WORLD_LOCAL_SIZE")
CUBLAS_WORKSPACE = ":4096:8"


@dataclass(frozen=True)
class DistEnv:
    """This process's place in a launch; ``sources`` names the variable behind each value."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    local_world_size: int = 1
    sources: tuple[tuple[str, str], ...] = ()

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _read_int(env: Mapping[str, str], names: tuple[str, ...], default: int) -> tuple[int, str]:
    for name in names:
        raw = env.get(name)
        if raw is None or raw.strip() == "":
            continue
        try:
            value = int(raw)
        except ValueError:
            raise ValueError(f"environment variable {name}={raw!r} is not an integer") from None
        if value < 0:
            raise ValueError(f"environment variable {name}={value} must be >= 0")
        return value, name
    return default, "default"


def dist_env(environ: Mapping[str, str] | None = None) -> DistEnv:
    """Rank, local rank and world sizes from ``environ`` (default ``os.environ``)."""
    env = os.environ if environ is None else environ
    rank, r_src = _read_int(env, RANK_VARS, 0)
    local, l_src = _read_int(env, LOCAL_RANK_VARS, 0)
    world, w_src = _read_int(env, WORLD_SIZE_VARS, 1)
    local_world, lw_src = _read_int(env, LOCAL_WORLD_SIZE_VARS, world)
    if world < 1:
        raise ValueError(f"environment variable {w_src}={world} must be >= 1")
    if rank >= world:
        raise ValueError(f"rank {rank} (from {r_src}) must be below the world size {world} (from {w_src})")
    if local >= max(local_world, 1) and lw_src != "default":
        raise ValueError(f"local rank {local} (from {l_src}) must be below the local world size "
                         f"{local_world} (from {lw_src})")
    sources = (("rank", r_src), ("local_rank", l_src), ("world_size", w_src), ("local_world_size", lw_src))
    return DistEnv(rank, local, world, local_world, sources)


def rank() -> int:
    return dist_env().rank


def local_rank() -> int:
    return dist_env().local_rank


def world_size() -> int:
    return dist_env().world_size


def _process_group_exists() -> bool:
    import torch.distributed as tdist

    return tdist.is_available() and tdist.is_initialized()


def set_deterministic(enabled: bool = True) -> None:
    """Deterministic kernels and reductions; call before the process group and CUDA exist.

    Enabling sets ``torch.use_deterministic_algorithms(True, warn_only=True)``, cuDNN
    deterministic mode, ``CUBLAS_WORKSPACE_CONFIG`` (unless set) and ``HCCL_DETERMINISTIC=true``.
    HCCL reads its variable when the process group is created, so enabling afterwards raises
    RuntimeError. Disabling resets torch's flags only and leaves the environment alone.
    """
    import torch

    if enabled and _process_group_exists():
        raise RuntimeError(
            "set_deterministic(True) was called after torch.distributed.init_process_group: "
            "HCCL_DETERMINISTIC is read when the process group is created; call it first")
    if enabled:
        if "CUBLAS_WORKSPACE_CONFIG" not in os.environ:
            if torch.cuda.is_initialized():
                warnings.warn("CUDA is already initialised; CUBLAS_WORKSPACE_CONFIG may not take effect "
                              "(call set_deterministic before any CUDA work)", stacklevel=2)
            os.environ["CUBLAS_WORKSPACE_CONFIG"] = CUBLAS_WORKSPACE
        os.environ["HCCL_DETERMINISTIC"] = "true"
    torch.use_deterministic_algorithms(enabled, warn_only=True)
    torch.backends.cudnn.deterministic = enabled
    if enabled:
        torch.backends.cudnn.benchmark = False


def deterministic_state() -> dict:
    """What :func:`set_deterministic` controls, as it stands in this process (``geosem env``)."""
    import torch

    return {
        "deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
        "warn_only": torch.is_deterministic_algorithms_warn_only_enabled(),
        "cudnn_deterministic": bool(torch.backends.cudnn.deterministic),
        "cudnn_benchmark": bool(torch.backends.cudnn.benchmark),
        "CUBLAS_WORKSPACE_CONFIG": os.environ.get("CUBLAS_WORKSPACE_CONFIG"),
        "HCCL_DETERMINISTIC": os.environ.get("HCCL_DETERMINISTIC"),
    }
