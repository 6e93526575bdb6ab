"""Hugging Face checkpoint folders <-> Flax state for SAM 2.

The module tree mirrors transformers' ``Sam2Model``, so a parameter's path is its tensor name
once Flax's leaf names and layouts are turned into PyTorch's by the table below. Video-only
tensors of the released checkpoints (memory encoder, memory attention, object pointers) are
skipped, counted and logged; anything else missing, extra or mis-shaped is an error naming it.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import re
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
from flax import nnx
from safetensors import safe_open
from safetensors.flax import save_file

from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.models import lora

from .config import LoraConfig, Sam2Config, read_hf_config, to_hf_config
from .layers import Buffer

log = logging.getLogger(__name__)

# Flax leaf name -> PyTorch leaf name; the layout change is chosen by the tensor's rank.
_LEAF_RENAMES = {"kernel": "weight", "scale": "weight"}
_TO_TORCH: dict[int, Callable[[jax.Array], jax.Array]] = {
    2: lambda a: a.T,                          # Linear (in, out) -> (out, in)
    4: lambda a: a.transpose(3, 2, 0, 1),      # Conv (kh, kw, in, out) -> (out, in, kh, kw)
}
_FROM_TORCH: dict[int, Callable[[jax.Array], jax.Array]] = {
    2: lambda a: a.T,
    4: lambda a: a.transpose(2, 3, 1, 0),
}

# Tensors of the video model that an image model does not use (transformers ignores them too).
VIDEO_ONLY = re.compile(
    r"^(memory_|mask_downsample|object_pointer_proj|temporal_positional_encoding_projection_layer|"
    r"no_memory_positional_encoding|no_object_pointer|occlusion_spatial_embedding_parameter)"
)


def hf_name(path: tuple) -> tuple[str, bool]:
    """The checkpoint name of a Flax state path, and whether its layout is transposed."""
    *parents, leaf = (str(p) for p in path)
    renamed = _LEAF_RENAMES.get(leaf, leaf)
    return ".".join([*parents, renamed]), leaf == "kernel"


def _base_params(model: nnx.Module) -> nnx.State:
    """Checkpoint tensors: ``nnx.Param`` and buffers (``LoRAParam`` adapters are neither)."""
    return nnx.state(model, nnx.Any(nnx.Param, Buffer))


def name_map(model: nnx.Module) -> dict[str, tuple[tuple, tuple[int, ...], bool]]:
    """``{hf name: (flax path, hf shape, transposed)}`` for every checkpoint tensor of ``model``."""
    table = {}
    for path, var in nnx.to_flat_state(_base_params(model)):
        name, transposed = hf_name(path)
        shape = tuple(var.get_value().shape)
        if transposed:
            shape = tuple(jax.eval_shape(_TO_TORCH[len(shape)], jax.ShapeDtypeStruct(shape, jnp.float32)).shape)
        table[name] = (path, shape, transposed)
    return table


def _read_tensors(folder: Path) -> dict[str, jax.Array]:
    index = folder / "model.safetensors.index.json"
    if index.exists():
        files = sorted(set(json.loads(index.read_text())["weight_map"].values()))
    elif (folder / "model.safetensors").exists():
        files = ["model.safetensors"]
    else:
        raise FileNotFoundError(f"{folder}: no model.safetensors or model.safetensors.index.json")
    tensors = {}
    for file in files:
        with safe_open(folder / file, framework="flax") as handle:
            for key in handle.keys():
                tensors[key] = handle.get_tensor(key)
    return tensors


@functools.lru_cache(maxsize=8)
def _abstract(cls: type, config: Sam2Config) -> tuple[nnx.GraphDef, nnx.State]:
    """Shapes and structure of ``cls(config)`` without allocating (tracing the init is slow)."""
    return nnx.split(nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0))))


def load_pretrained(cls: type, folder: str | Path, *, config: Sam2Config | None = None,
                    dtype: jnp.dtype | None = None) -> nnx.Module:
    """Fills ``cls(config)`` from the checkpoint in ``folder`` (no random init); LoRA adapters start at zero effect."""
    folder = Path(folder)
    config = read_hf_config(folder) if config is None else config
    # Adapters are never in a checkpoint: load the base model, then wrap it.
    graphdef, state = _abstract(cls, dataclasses.replace(config, lora=LoraConfig()))
    tensors = _read_tensors(folder)
    table = name_map(nnx.merge(graphdef, state))
    skipped = sorted(k for k in tensors if k not in table and VIDEO_ONLY.match(k))
    if skipped:
        log.info("skipped %d video-only tensors of %s (e.g. %s)", len(skipped), folder, skipped[0])
    extra = sorted(set(tensors) - set(table) - set(skipped))
    missing = sorted(set(table) - set(tensors))
    problems = []
    if missing:
        problems.append(f"missing tensors: {', '.join(missing)}")
    if extra:
        problems.append(f"unexpected tensors: {', '.join(extra)}")
    for name, (_, shape, _) in table.items():
        if name in tensors and tuple(tensors[name].shape) != shape:
            problems.append(f"{name}: checkpoint shape {tuple(tensors[name].shape)}, model expects {shape}")
    if problems:
        raise CheckpointError(f"checkpoint {folder} does not fit the SAM 2 config: " + "; ".join(problems))
    by_path = {path: (name, transposed) for name, (path, _, transposed) in table.items()}
    leaves = []
    for path, var in nnx.to_flat_state(state):
        name, transposed = by_path[path]
        array = _FROM_TORCH[tensors[name].ndim](tensors[name]) if transposed else tensors[name]
        leaves.append((path, var.replace(jnp.asarray(array, dtype))))
    model = nnx.merge(graphdef, nnx.from_flat_state(leaves))
    model.add_lora(config.lora)
    return model


def save_pretrained(model: nnx.Module, folder: str | Path) -> Path:
    """Writes ``config.json`` and ``model.safetensors`` in the weights' own dtype, adapters merged."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    values = dict(nnx.to_flat_state(lora.merged_state(model)))
    values.update(nnx.to_flat_state(nnx.state(model, Buffer)))
    tensors = {}
    for name, (path, _, transposed) in name_map(model).items():
        array = values[path].get_value()
        tensors[name] = _TO_TORCH[array.ndim](array) if transposed else array
    save_file(tensors, str(folder / "model.safetensors"), metadata={"format": "pt"})
    hf = to_hf_config(model.config)
    hf["dtype"] = str(next(iter(tensors.values())).dtype)
    (folder / "config.json").write_text(json.dumps(hf, indent=2) + "\n")
    return folder


def transformers_model(cfg: Sam2Config, seed: int | None = None):
    """transformers' ``Sam2Model`` for ``cfg`` (eval mode), for parity tests and benchmarks.

    With a ``seed``, every tensor is redrawn at random so that no weight the default init leaves
    at zero hides a mistake: matrices with std ``1 / sqrt(fan_in)`` (activations stay O(1) at any
    depth), vectors with std 0.1, norm scales around 1. Needs torch.
    """
    import torch
    import transformers

    hf = to_hf_config(cfg)
    vision = dict(hf["vision_config"])
    # The backbone must be a config object: a nested dict is not turned into one.
    vision["backbone_config"] = transformers.Sam2HieraDetConfig(**vision["backbone_config"])
    config = transformers.Sam2Config(vision_config=transformers.Sam2VisionConfig(**vision),
                                     prompt_encoder_config=hf["prompt_encoder_config"],
                                     mask_decoder_config=hf["mask_decoder_config"])
    model = transformers.Sam2Model(config).eval()
    if seed is not None:
        generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            for name, tensor in model.state_dict().items():
                fan_in = math.prod(tensor.shape[1:]) if tensor.ndim > 1 else 100
                noise = torch.randn(tensor.shape, generator=generator) / math.sqrt(fan_in)
                tensor.copy_(noise + (1.0 if "norm" in name and name.endswith("weight") else 0.0))
    return model
