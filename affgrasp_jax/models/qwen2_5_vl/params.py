"""Hugging Face checkpoint <-> Flax state, through an explicit name map.

Checkpoint names (``model.layers.3.self_attn.q_proj.weight``, ``visual.merger.mlp.0.weight``, ...)
map to model paths (``model/layers/3/self_attn/q_proj/kernel``, ``visual/merger/fc1/kernel``) by the
rules of ``NAME_MAP``; each rule also names how the tensor changes on the way: ``linear`` weights are
transposed (torch keeps (out, in)), the patch-embedding Conv3d kernel is flattened to a matmul,
everything else is copied. transformers 5's in-memory prefixes (``model.language_model.``,
``model.visual.``) are accepted too. Loading streams one tensor at a time from the safetensors
files onto its final device placement, so a model is held in memory once.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, traverse_util
from safetensors import safe_open
from safetensors.flax import save_file

from affgrasp_jax.errors import CheckpointError
from affgrasp_jax.models.lora import merged_state
from affgrasp_jax.parallel.partition import QWEN2_5_VL_RULES, path_name, spec_for

from .config import from_hf_config, to_hf_config

# (checkpoint name, model path, conversion, names {m} stands for); {n} is a block or layer index
NAME_MAP: tuple[tuple[str, str, str, tuple[str, ...]], ...] = (
    ("visual.patch_embed.proj.weight", "visual/patch_embed/proj/kernel", "conv", ()),
    ("visual.blocks.{n}.{m}.weight", "visual/blocks/{n}/{m}/weight", "copy", ("norm1", "norm2")),
    ("visual.blocks.{n}.attn.{m}.weight", "visual/blocks/{n}/attn/{m}/kernel", "linear", ("qkv", "proj")),
    ("visual.blocks.{n}.attn.{m}.bias", "visual/blocks/{n}/attn/{m}/bias", "copy", ("qkv", "proj")),
    ("visual.blocks.{n}.mlp.{m}.weight", "visual/blocks/{n}/mlp/{m}/kernel", "linear", ("gate_proj", "up_proj", "down_proj")),
    ("visual.blocks.{n}.mlp.{m}.bias", "visual/blocks/{n}/mlp/{m}/bias", "copy", ("gate_proj", "up_proj", "down_proj")),
    ("visual.merger.ln_q.weight", "visual/merger/ln_q/weight", "copy", ()),
    ("visual.merger.mlp.0.weight", "visual/merger/fc1/kernel", "linear", ()),
    ("visual.merger.mlp.0.bias", "visual/merger/fc1/bias", "copy", ()),
    ("visual.merger.mlp.2.weight", "visual/merger/fc2/kernel", "linear", ()),
    ("visual.merger.mlp.2.bias", "visual/merger/fc2/bias", "copy", ()),
    ("model.embed_tokens.weight", "model/embed_tokens/weight", "copy", ()),
    ("model.layers.{n}.{m}.weight", "model/layers/{n}/{m}/weight", "copy", ("input_layernorm", "post_attention_layernorm")),
    ("model.layers.{n}.self_attn.{m}.weight", "model/layers/{n}/self_attn/{m}/kernel", "linear", ("q_proj", "k_proj", "v_proj", "o_proj")),
    ("model.layers.{n}.self_attn.{m}.bias", "model/layers/{n}/self_attn/{m}/bias", "copy", ("q_proj", "k_proj", "v_proj")),
    ("model.layers.{n}.mlp.{m}.weight", "model/layers/{n}/mlp/{m}/kernel", "linear", ("gate_proj", "up_proj", "down_proj")),
    ("model.norm.weight", "model/norm/weight", "copy", ()),
    ("lm_head.weight", "lm_head/weight", "copy", ()),
)

# transformers 5 names its modules model.language_model.* and model.visual.* in memory
_ALIASES = ((r"^model\.language_model\.", "model."), (r"^model\.visual\.", "visual."))


def _regex(template: str, names: tuple[str, ...]) -> re.Pattern:
    escaped = re.escape(template).replace(r"\{n\}", r"(?P<n>\d+)")
    return re.compile("^" + escaped.replace(r"\{m\}", "(?P<m>" + "|".join(names) + ")") + "$")


_COMPILED = [
    (_regex(name, names), _regex(path, names), name, path, kind) for name, path, kind, names in NAME_MAP
]


def checkpoint_to_path(name: str) -> tuple[str, str] | None:
    """(model path, conversion) of a checkpoint tensor name, or None when no rule maps it."""
    for pattern, replacement in _ALIASES:
        name = re.sub(pattern, replacement, name)
    for name_regex, _, _, path, kind in _COMPILED:
        match = name_regex.match(name)
        if match:
            return path.format(**match.groupdict()), kind
    return None


def path_to_checkpoint(path: str) -> tuple[str, str]:
    """(checkpoint name, conversion) of a model path: the inverse of ``checkpoint_to_path``."""
    for _, path_regex, name, _, kind in _COMPILED:
        match = path_regex.match(path)
        if match:
            return name.format(**match.groupdict()), kind
    raise CheckpointError(f"model parameter {path} has no checkpoint name")


def to_model_layout(array: Any, kind: str) -> Any:
    """Checkpoint tensor -> model array layout."""
    if kind == "linear":
        return array.T
    if kind == "conv":  # (out, C, T, P, P) -> (C*T*P*P, out): pixel_values rows are flattened (C, T, P, P)
        return array.reshape(array.shape[0], -1).T
    return array


def to_checkpoint_layout(array: Any, kind: str, conv_shape: tuple[int, ...] | None = None) -> Any:
    """Model array -> checkpoint tensor layout."""
    if kind == "linear":
        return array.T
    if kind == "conv":
        return array.T.reshape(conv_shape)
    return array


def _tensor_files(folder: Path) -> dict[str, Path]:
    index = folder / "model.safetensors.index.json"
    if index.exists():
        weight_map = json.loads(index.read_text())["weight_map"]
        return {name: folder / file for name, file in weight_map.items()}
    single = folder / "model.safetensors"
    if not single.exists():
        raise CheckpointError(f"{folder} has neither model.safetensors nor model.safetensors.index.json")
    with safe_open(single, framework="flax") as f:
        return {name: single for name in f.keys()}


def _iter_tensors(files: dict[str, Path], names: list[str]) -> Iterator[tuple[str, jax.Array]]:
    """Yields the requested tensors file by file, so each file is opened once."""
    by_file: dict[Path, list[str]] = {}
    for name in names:
        by_file.setdefault(files[name], []).append(name)
    for file, file_names in by_file.items():
        with safe_open(file, framework="flax") as f:
            for name in file_names:
                yield name, f.get_tensor(name)


def load_pretrained(
    cls: type, folder: str | Path, *, dtype: str | None = None, param_dtype: str | None = None,
    mesh: jax.sharding.Mesh | None = None, rules: Any = None,
) -> nnx.Module:
    """Builds ``cls`` from a checkpoint folder; see ``Qwen2_5_VLForConditionalGeneration.from_pretrained``."""
    folder = Path(folder)
    config_file = folder / "config.json"
    if not config_file.exists():
        raise CheckpointError(f"{folder} has no config.json")
    overrides = {}
    if dtype is not None:
        overrides["dtype"] = dtype
        overrides["param_dtype"] = param_dtype or dtype
    elif param_dtype is not None:
        overrides["param_dtype"] = param_dtype
    config = from_hf_config(json.loads(config_file.read_text()), **overrides)
    abstract = nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0)))
    graphdef, abstract_state = nnx.split(abstract)
    expected = {path_name(path): var.get_value() for path, var in nnx.to_flat_state(abstract_state)}

    files = _tensor_files(folder)
    wanted: dict[str, tuple[str, str]] = {}
    unexpected = []
    for name in files:
        mapped = checkpoint_to_path(name)
        if mapped is None or mapped[0] not in expected:
            if mapped is not None and mapped[0] == "lm_head/weight" and config.tie_word_embeddings:
                continue  # tied checkpoints may still carry the shared matrix twice
            unexpected.append(name)
        else:
            wanted[name] = mapped
    if unexpected:
        raise CheckpointError(f"unexpected tensor(s) in {folder}: {', '.join(sorted(unexpected)[:10])}")
    found = {path for path, _ in wanted.values()}
    missing = sorted(set(expected) - found)
    if missing:
        raise CheckpointError(f"missing tensor(s) in {folder}: {', '.join(path_to_checkpoint(p)[0] for p in missing[:10])}")

    rules = QWEN2_5_VL_RULES if rules is None else rules
    loaded: dict[tuple, jax.Array] = {}
    for name, tensor in _iter_tensors(files, list(wanted)):
        path, kind = wanted[name]
        target = expected[path]
        array = to_model_layout(tensor, kind)
        if tuple(array.shape) != tuple(target.shape):
            raise CheckpointError(
                f"tensor {name} has shape {tuple(tensor.shape)}, the model needs {to_checkpoint_shape(target.shape, kind, tensor.shape)}"
            )
        array = array.astype(target.dtype)
        if mesh is not None:
            sharding = jax.sharding.NamedSharding(mesh, spec_for(path, target.shape, rules, mesh))
            host = np.asarray(array)
            array = jax.make_array_from_callback(host.shape, sharding, lambda index, host=host: host[index])
            del host
        loaded[tuple(int(p) if p.isdigit() else p for p in path.split("/"))] = array
        del tensor
    nnx.replace_by_pure_dict(abstract_state, traverse_util.unflatten_dict(loaded))
    return nnx.merge(graphdef, abstract_state)


def to_checkpoint_shape(shape: tuple[int, ...], kind: str, like: tuple[int, ...]) -> tuple[int, ...]:
    """The checkpoint shape the model shape ``shape`` corresponds to (for error messages)."""
    if kind == "linear":
        return tuple(reversed(shape))
    if kind == "conv":
        return (shape[1], *like[1:])
    return tuple(shape)


def export_tensors(model: nnx.Module) -> dict[str, jax.Array]:
    """Checkpoint name -> tensor of every model parameter, LoRA adapters merged into their kernels."""
    vision = model.config.vision
    conv_shape = (vision.hidden_size, vision.in_channels, vision.temporal_patch_size, vision.patch_size, vision.patch_size)
    tensors = {}
    for path, var in nnx.to_flat_state(merged_state(model)):
        name, kind = path_to_checkpoint(path_name(path))
        tensors[name] = to_checkpoint_layout(var.get_value(), kind, conv_shape)
    return tensors


def save_pretrained(model: nnx.Module, folder: str | Path, *, max_shard_bytes: int = 4 << 30) -> None:
    """Writes ``config.json`` + ``model.safetensors`` (or shards and ``model.safetensors.index.json``).

    Tensors reach the host one shard at a time, so saving needs one shard of host memory.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(to_hf_config(model.config), indent=2) + "\n")
    tensors = export_tensors(model)
    groups: list[list[str]] = [[]]
    size = 0
    for name in sorted(tensors):
        nbytes = tensors[name].size * tensors[name].dtype.itemsize
        if groups[-1] and size + nbytes > max_shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(name)
        size += nbytes
    files = ["model.safetensors"] if len(groups) == 1 else [
        f"model-{i:05d}-of-{len(groups):05d}.safetensors" for i in range(1, len(groups) + 1)
    ]
    for file, names in zip(files, groups):
        shard = {name: jnp.asarray(np.ascontiguousarray(jax.device_get(tensors[name]))) for name in names}
        save_file(shard, str(folder / file), metadata={"format": "pt"})
        del shard
    if len(groups) > 1:
        total = sum(t.size * t.dtype.itemsize for t in tensors.values())
        index = {
            "metadata": {"total_size": int(total)},
            "weight_map": {name: file for file, names in zip(files, groups) for name in names},
        }
        (folder / "model.safetensors.index.json").write_text(json.dumps(index, indent=2) + "\n")
