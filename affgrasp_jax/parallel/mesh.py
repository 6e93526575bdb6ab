"""The device mesh: one mesh with named axes ``data``, ``fsdp`` and ``tensor`` for every model and run.

``data`` splits the batch, ``fsdp`` splits the batch too and shards parameters (gathered per layer
by XLA), ``tensor`` splits attention heads and MLP width. An axis of size 1 is free, so the same
layouts (``parallel.logical``) serve 1 CPU, 8 fake CPU devices, a GPU host or a TPU slice. A run's
``MeshConfig`` names the sizes; ``build_mesh`` makes its mesh and checks that the batch splits.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import numpy as np
from jax.sharding import Mesh

from affgrasp_jax.config import ConfigError, number

AXES: tuple[str, str, str] = ("data", "fsdp", "tensor")


def make_mesh(data: int = -1, fsdp: int = 1, tensor: int = 1, devices: list | None = None) -> Mesh:
    """A (data, fsdp, tensor) mesh over ``devices`` (default: all); one size may be -1 for "the rest"."""
    devices = list(jax.devices() if devices is None else devices)
    sizes = [data, fsdp, tensor]
    if sizes.count(-1) > 1:
        raise ValueError(f"at most one mesh axis may be -1, got data={data} fsdp={fsdp} tensor={tensor}")
    if any(s == 0 or s < -1 for s in sizes):
        raise ValueError(f"mesh axis sizes must be positive or -1, got data={data} fsdp={fsdp} tensor={tensor}")
    known = int(np.prod([s for s in sizes if s != -1]))
    if -1 in sizes:
        if len(devices) % known:
            raise ValueError(f"{len(devices)} devices do not divide into fsdp*tensor*data with fixed sizes {known}")
        sizes[sizes.index(-1)] = len(devices) // known
    if int(np.prod(sizes)) != len(devices):
        raise ValueError(
            f"mesh data={sizes[0]} fsdp={sizes[1]} tensor={sizes[2]} needs {int(np.prod(sizes))} devices, "
            f"have {len(devices)}"
        )
    return Mesh(np.asarray(devices).reshape(sizes), AXES)


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """Mesh axis sizes; one may be -1 for "the remaining devices" (the default: all on ``data``).

    Sizes without a -1 take the first ``data * fsdp * tensor`` devices.
    """

    data: int = number(-1, ge=-1)
    fsdp: int = number(1, ge=-1)
    tensor: int = number(1, ge=-1)


def build_mesh(cfg: MeshConfig, batch_size: int, devices: Sequence[Any] | None = None, field: str = "mesh") -> Mesh:
    """The mesh of ``cfg`` over ``devices`` (default: this process's); ``ConfigError``, naming the config
    ``field``, when it cannot be built or cannot hold ``batch_size``."""
    sizes = (cfg.data, cfg.fsdp, cfg.tensor)
    devices = list(jax.devices() if devices is None else devices)
    if -1 not in sizes:
        wanted = int(np.prod(sizes)) if min(sizes) > 0 else 0
        if wanted > len(devices):
            raise ConfigError(
                f"{field} data={cfg.data} fsdp={cfg.fsdp} tensor={cfg.tensor} needs {wanted} devices, "
                f"this process has {len(devices)}"
            )
        devices = devices[:wanted] if wanted else devices
    try:
        mesh = make_mesh(*sizes, devices=devices)
    except ValueError as err:
        raise ConfigError(f"{field}: {err}") from err
    parallel = data_parallel_size(mesh)
    if batch_size % parallel:
        raise ConfigError(
            f"batch_size {batch_size} is not divisible by the data-parallel size "
            f"{parallel} ({field} data={mesh.shape['data']} x fsdp={mesh.shape['fsdp']})"
        )
    return mesh


def data_parallel_size(mesh: Mesh) -> int:
    """How many ways the batch is split: ``data`` x ``fsdp``."""
    return mesh.shape["data"] * mesh.shape["fsdp"]


def local_mesh(cfg: MeshConfig) -> Mesh:
    """The mesh of ``cfg`` over this process's devices (``jax.local_devices()``), for ``QwenResponder``.

    Several processes of an evaluation answer disjoint rows, so each has a mesh of its own. Any
    batch fits: ``QwenResponder`` pads its rows to the mesh's data axes.
    """
    return build_mesh(cfg, 0, jax.local_devices())  # batch size 0: every data-parallel size divides it


def mesh_summary(mesh: Mesh) -> dict[str, int]:
    """What a report says of ``mesh``: its ``data``, ``fsdp`` and ``tensor`` sizes and its ``devices``."""
    return {**{axis: int(size) for axis, size in mesh.shape.items()}, "devices": int(mesh.devices.size)}
