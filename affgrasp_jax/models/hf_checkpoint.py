"""Hugging Face checkpoint folders (``config.json`` + safetensors) <-> Flax NNX models, for every port.

A model brings two things: its config conversion (``config.json`` dict <-> config dataclass) and
a ``NameMap`` (model parameter path -> checkpoint tensor name and layout change). Everything else
is here, the same for both models:

- Loading finds the tensors through ``model.safetensors.index.json`` or ``model.safetensors``,
  checks the names and shapes against the model built abstractly from the config (no weights
  allocated), then streams one tensor at a time from disk onto its final placement (its
  ``NamedSharding`` under ``mesh``), so a model is held in memory once.
- Every problem with a folder is a ``CheckpointError`` naming it: no folder, no or corrupt
  ``config.json``, no safetensors, a corrupt index or tensor file, missing, unexpected or
  mis-shaped tensors (all of them listed, up to ten of each).
- Saving writes ``config.json`` and the tensors in the model's parameter dtype (LoRA adapters
  merged), sharded with an index past ``max_shard_bytes``; tensors reach the host one shard at a time.
- LoRA adapters alone are a PEFT folder (``adapter_config.json`` + ``adapter_model.safetensors``)
  both ways: ``save_adapters`` writes one that ``peft`` applies to transformers' model, and
  ``load_adapters`` puts one written by ``peft`` (or ``save_adapters``) onto our model, the
  ``NameMap`` giving the module names both ways; what our LoRA layers cannot hold is refused.

A model class inherits ``Pretrained`` and sets its ``checkpoint_format``; it then has the one
``from_pretrained`` / ``save_pretrained`` pair of the package, and ``load_adapters`` / ``save_adapters``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import re
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterator, Mapping, Sequence, TypeVar

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, traverse_util
from jax.sharding import PartitionSpec as P
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save_file

from affgrasp_jax.config import ConfigError
from affgrasp_jax.errors import DISK_ERRNOS, CheckpointError, DiskError
from affgrasp_jax.models import stacked
from affgrasp_jax.models.dtypes import dtype_overrides, normalize_dtype
from affgrasp_jax.models.lora import LoraConfig, apply_lora, layer_names, linear_layers, lora_layers, merged_state
from affgrasp_jax.parallel.logical import TRAINING, LogicalRules, logical_spec, path_name, variable_axes

log = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"
MAX_SHARD_BYTES = 4 << 30  # transformers' default shard size
_LISTED = 10  # names listed per kind of problem

Config = TypeVar("Config")


class Layout:
    """How a tensor changes between the checkpoint (PyTorch layout) and the model: identity here."""

    def to_model(self, array: np.ndarray) -> np.ndarray:
        return array

    def to_checkpoint(self, array: np.ndarray) -> np.ndarray:
        return array

    def checkpoint_shape(self, model_shape: tuple[int, ...]) -> tuple[int, ...]:
        """The checkpoint shape of a model array of ``model_shape``."""
        return tuple(jax.eval_shape(self.to_checkpoint, jax.ShapeDtypeStruct(model_shape, np.float32)).shape)


class Transposed(Layout):
    """Axes permuted: ``nn.Linear`` ``(out, in)`` -> ``(in, out)`` kernels, PyTorch convs -> NHWC kernels."""

    def __init__(self, to_model_axes: tuple[int, ...]) -> None:
        self.axes = tuple(to_model_axes)
        self.inverse = tuple(int(i) for i in np.argsort(self.axes))

    def to_model(self, array: np.ndarray) -> np.ndarray:
        return array.transpose(self.axes)

    def to_checkpoint(self, array: np.ndarray) -> np.ndarray:
        return array.transpose(self.inverse)


COPY = Layout()
LINEAR = Transposed((1, 0))


class NameMap:
    """A model's checkpoint names: subclasses give ``tensor`` and, where needed, ``canonical`` / ``skip``."""

    def tensor(self, path: str, shape: tuple[int, ...]) -> tuple[str, Layout]:
        """Checkpoint name and layout of the model parameter at ``path`` (``a/b/0/kernel``) of ``shape``."""
        raise NotImplementedError

    def canonical(self, name: str) -> str:
        """The spelling ``tensor`` uses for a checkpoint name that has several (prefix aliases)."""
        return name

    def skip(self, name: str) -> bool:
        """Whether the checkpoint may hold ``name`` although the model does not use it."""
        return False

    def module(self, name: str) -> str:
        """The module of checkpoint name ``name`` (without ``.weight``) as transformers' live model
        names it, which is what PEFT addresses; the same name where the two agree."""
        return name


# --------------------------------------------------------------------------------------------
# Reading


def _check_folder(folder: Path) -> None:
    if not folder.is_dir():
        raise CheckpointError(
            f"checkpoint folder {folder} does not exist"
            if not folder.exists()
            else f"checkpoint folder {folder} is a file, not a folder"
        )


def read_config(folder: str | Path, from_hf: Callable[[dict[str, Any]], Config]) -> Config:
    """The config of ``folder/config.json`` through ``from_hf``; a ``CheckpointError`` naming the file."""
    folder = Path(folder)
    _check_folder(folder)
    path = folder / CONFIG_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{folder} has no {CONFIG_FILE}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path} cannot be read as JSON: {err}") from err
    except RecursionError:
        raise CheckpointError(f"{path} is nested too deeply to be a model config") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path} must hold a JSON object, got {type(data).__name__}")
    try:
        for key in ("dtype", "torch_dtype"):  # the weights' dtype as transformers writes it
            if data.get(key) is not None:
                normalize_dtype(data[key], field=key)
        return from_hf(data)
    except ConfigError as err:
        raise CheckpointError(f"{path}: {err}") from err
    except (TypeError, ValueError, KeyError, AttributeError, ZeroDivisionError) as err:  # a field of the wrong kind
        raise CheckpointError(f"{path} does not describe a valid model: {type(err).__name__}: {err}") from err


def tensor_files(folder: Path) -> dict[str, Path]:
    """Checkpoint tensor name -> the safetensors file holding it (sharded or single-file folders)."""
    index = folder / INDEX_FILE
    if index.exists():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
            files = {str(name): folder / str(file) for name, file in weight_map.items()}
        except (
            OSError,
            UnicodeDecodeError,
            json.JSONDecodeError,
            KeyError,
            TypeError,
            AttributeError,
            RecursionError,
        ) as err:
            raise CheckpointError(
                f"{index} is not a valid safetensors index (a JSON object with a "
                f"weight_map): {type(err).__name__}: {err}"
            ) from err
        absent = sorted({str(f.name) for f in files.values() if not f.is_file()})
        if absent:
            raise CheckpointError(f"{index} names shard file(s) missing from {folder}: {', '.join(absent[:_LISTED])}")
        return files
    single = folder / SINGLE_FILE
    if not single.is_file():
        raise CheckpointError(f"{folder} has neither {SINGLE_FILE} nor {INDEX_FILE}")
    with _open(single) as f:
        return {name: single for name in f.keys()}


def _open(file: Path) -> Any:
    try:
        return safe_open(file, framework="numpy")
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{file} is not a readable safetensors file: {err}") from err


def _read(file: Path, names: list[str]) -> Iterator[tuple[str, np.ndarray]]:
    """The named tensors of ``file``, one at a time, as host arrays."""
    with _open(file) as f:
        for name in names:
            try:
                yield name, f.get_tensor(name)
            except (SafetensorError, OSError, ValueError) as err:  # truncated data, a name the header lacks
                raise CheckpointError(f"tensor {name} of {file} cannot be read: {err}") from err


def _headers(files: Mapping[str, Path], names: list[str]) -> dict[str, tuple[tuple[int, ...], str]]:
    """Stored shapes and dtypes (``F32``, ``BF16``, ``I8``, ...) of ``names`` from the files' headers
    (no tensor data is read)."""
    by_file: dict[Path, list[str]] = {}
    for name in names:
        by_file.setdefault(files[name], []).append(name)
    shapes = {}
    for file, file_names in by_file.items():
        with _open(file) as f:
            stored = set(f.keys())
            for name in file_names:
                if name not in stored:
                    raise CheckpointError(f"the index places tensor {name} in {file.name}, which does not hold it")
                header = f.get_slice(name)
                shapes[name] = tuple(header.get_shape()), header.get_dtype()
    return shapes


def _listing(names: list[str], separator: str = ", ") -> str:
    more = f" and {len(names) - _LISTED} more" if len(names) > _LISTED else ""
    return separator.join(names[:_LISTED]) + more


def load_pretrained(
    cls: type[nnx.Module],
    folder: str | Path,
    *,
    from_hf: Callable[[dict[str, Any]], Any],
    name_map: Callable[[Any], NameMap],
    dtype: Any = None,
    param_dtype: Any = None,
    config: Any = None,
    mesh: jax.sharding.Mesh | None = None,
    rules: LogicalRules = TRAINING,
) -> nnx.Module:
    """Builds ``cls(config)`` from the checkpoint in ``folder`` (see the module docstring).

    ``config`` replaces the one of ``config.json``; ``dtype`` then sets the compute dtype and,
    unless ``param_dtype`` is given, the weights' dtype. With a ``mesh`` each tensor goes straight
    onto the sharding its logical axes get from the layout ``rules`` (``parallel.logical``).
    """
    folder = Path(folder)
    _check_folder(folder)
    config = read_config(folder, from_hf) if config is None else config
    config = dtype_overrides(config, dtype, param_dtype)
    abstract = nnx.eval_shape(lambda: cls(config, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(abstract)
    flat = nnx.to_flat_state(state)
    expected = {path_name(path): var.get_value() for path, var in flat}
    axes = {path_name(path): variable_axes(var, path_name(path)) for path, var in flat} if mesh is not None else {}
    names = name_map(config)
    # checkpoint name -> (model path, layout, layer index in a stacked variable or None)
    wanted: dict[str, tuple[str, Layout, int | None]] = {}
    for path, var in flat:
        for name, layout, layer in checkpoint_names(names, path, var):
            wanted[name] = (path_name(path), layout, layer)

    files = tensor_files(folder)
    by_canonical = {names.canonical(name): name for name in files}
    skipped = sorted(n for c, n in by_canonical.items() if c not in wanted and names.skip(c))
    unexpected = sorted(n for c, n in by_canonical.items() if c not in wanted and not names.skip(c))
    missing = sorted(set(wanted) - set(by_canonical))
    problems = []
    if missing:
        problems.append(f"missing tensor(s) {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected tensor(s) {_listing(unexpected)}")
    stored = _headers(files, [by_canonical[c] for c in wanted if c in by_canonical])
    misfits = []
    for canonical, (path, layout, layer) in wanted.items():
        if canonical in by_canonical:
            need = layout.checkpoint_shape(tuple(expected[path].shape)[0 if layer is None else 1 :])
            have, kind = stored[by_canonical[canonical]]
            if have != need:
                misfits.append(f"{by_canonical[canonical]} has shape {have}, the model needs {need}")
            if not kind.startswith(("F", "BF")):  # integer (quantised) weights would be cast without a word
                misfits.append(f"{by_canonical[canonical]} is stored as {kind}, not a floating dtype")
    if misfits:
        problems.append("; ".join(misfits[:_LISTED]))
    if problems:
        raise CheckpointError(f"checkpoint {folder} does not fit the {cls.__name__} config: " + "; ".join(problems))
    if skipped:
        log.info("skipped %d tensors of %s the model does not use (e.g. %s)", len(skipped), folder, skipped[0])

    loaded: dict[str, jax.Array] = {}
    by_file: dict[Path, list[str]] = {}
    for canonical in wanted:
        by_file.setdefault(files[by_canonical[canonical]], []).append(by_canonical[canonical])
    for file, file_names in by_file.items():
        for name, tensor in _read(file, file_names):
            path, layout, layer = wanted[names.canonical(name)]
            target = expected[path]
            host = np.ascontiguousarray(layout.to_model(tensor).astype(target.dtype))
            spec = None if mesh is None else logical_spec(axes[path], target.shape, mesh, rules)
            if layer is None:
                loaded[path] = _place(host, mesh, spec)
            else:  # one layer of a stacked variable: written into its device array, the host holds one layer
                if path not in loaded:
                    loaded[path] = _zeros(target.shape, target.dtype, mesh, spec)
                loaded[path] = _set_layer(
                    loaded[path], _place(host, mesh, None if spec is None else P(*spec[1:])), layer
                )
            del tensor, host
    loaded_tree = {
        tuple(int(p) if p.isdigit() else p for p in path.split("/")): array for path, array in loaded.items()
    }
    nnx.replace_by_pure_dict(state, traverse_util.unflatten_dict(loaded_tree))
    return nnx.merge(graphdef, state)


def checkpoint_names(names: NameMap, path: tuple, var: nnx.Variable) -> list[tuple[str, Layout, int | None]]:
    """(checkpoint name, layout, layer index) of each tensor the variable at ``path`` holds: itself,
    or one per layer of a stacked variable (``models.stacked``), named by its per-layer path."""
    shape = tuple(var.get_value().shape)
    per_layer = stacked.layer_paths(path, var)
    if per_layer is None:
        return [(*names.tensor(path_name(path), shape), None)]
    return [(*names.tensor(path_name(p), shape[1:]), i) for i, p in enumerate(per_layer)]


def _place(host: np.ndarray, mesh: jax.sharding.Mesh | None, spec: P | None) -> jax.Array:
    if mesh is None:
        return jax.device_put(host)
    sharding = jax.sharding.NamedSharding(mesh, spec)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _zeros(shape: tuple[int, ...], dtype: Any, mesh: jax.sharding.Mesh | None, spec: P | None) -> jax.Array:
    sharding = None if mesh is None else jax.sharding.NamedSharding(mesh, spec)
    return jax.jit(lambda: jnp.zeros(shape, dtype), out_shardings=sharding)()


@functools.partial(jax.jit, donate_argnums=0)
def _set_layer(stack: jax.Array, layer: jax.Array, index: int) -> jax.Array:
    return jax.lax.dynamic_update_index_in_dim(stack, layer.astype(stack.dtype), index, 0)


# --------------------------------------------------------------------------------------------
# Writing


def _named(state: nnx.State, name_map: NameMap) -> dict[str, tuple[jax.Array, Layout, int | None]]:
    """Checkpoint name -> (model array, layout, layer index in a stacked array or None) of every
    variable of ``state``."""
    tensors = {}
    for path, var in nnx.to_flat_state(state):
        for name, layout, layer in checkpoint_names(name_map, path, var):
            tensors[name] = (var.get_value(), layout, layer)
    return tensors


def _to_host(array: jax.Array, layout: Layout, layer: int | None) -> np.ndarray:
    part = array if layer is None else array[layer]
    return np.ascontiguousarray(layout.to_checkpoint(np.asarray(jax.device_get(part))))


def _nbytes(array: jax.Array, layer: int | None) -> int:
    return array.size // (1 if layer is None else array.shape[0]) * array.dtype.itemsize


def save_pretrained(
    state: nnx.State,
    folder: str | Path,
    *,
    hf_config: dict[str, Any],
    name_map: NameMap,
    max_shard_bytes: int = MAX_SHARD_BYTES,
) -> Path:
    """Writes ``config.json`` (``hf_config``) and the tensors of ``state``; returns the folder.

    ``state`` holds exactly the checkpoint's tensors (adapters already merged); past
    ``max_shard_bytes`` they are split into ``model-0000i-of-0000n.safetensors`` files with an index.
    """
    if max_shard_bytes < 1:
        raise ValueError(f"max_shard_bytes must be positive, got {max_shard_bytes}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = _named(state, name_map)
    groups: list[list[str]] = [[]]
    size = 0
    for name in sorted(tensors):
        nbytes = _nbytes(tensors[name][0], tensors[name][2])
        if groups[-1] and size + nbytes > max_shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(name)
        size += nbytes
    files = (
        [SINGLE_FILE]
        if len(groups) == 1
        else [f"model-{i:05d}-of-{len(groups):05d}.safetensors" for i in range(1, len(groups) + 1)]
    )
    for file, group in zip(files, groups):
        shard = {}
        for name in group:
            shard[name] = _to_host(*tensors[name])
        _save_safetensors(shard, folder / file)
        del shard
    stale = folder / INDEX_FILE
    if len(groups) > 1:
        total = sum(_nbytes(a, layer) for a, _, layer in tensors.values())
        index = {
            "metadata": {"total_size": int(total)},
            "weight_map": {name: file for file, group in zip(files, groups) for name in group},
        }
        stale.write_text(json.dumps(index, indent=2) + "\n")
    elif stale.exists():  # a sharded save of another model was here: its index would win on loading
        stale.unlink()
    (folder / CONFIG_FILE).write_text(json.dumps(hf_config, indent=2) + "\n")
    return folder


ADAPTER_CONFIG_FILE, ADAPTER_FILE = "adapter_config.json", "adapter_model.safetensors"
ADAPTER_PICKLE_FILE = "adapter_model.bin"


def _checkpoint_modules(name_map: NameMap, path: str, layer: Any) -> list[tuple[str, int | None]]:
    """(checkpoint name without ``.weight``, layer index or None) of the linear ``layer`` at model
    path ``path``: one, or one per layer of a stacked linear (``models.stacked``)."""
    shape = tuple(layer.kernel.get_value().shape[-2:])
    names = layer_names(path, layer)
    indices: list[int | None] = [None] if len(names) == 1 and names[0] == path else list(range(len(names)))
    return [(name_map.tensor(f"{name}/kernel", shape)[0].removesuffix(".weight"), i) for name, i in zip(names, indices)]


def save_adapters(
    model: nnx.Module, folder: str | Path, name_map: NameMap, base_model: str = "", task_type: str | None = None
) -> Path:
    """Writes the LoRA adapters of ``model`` alone as a PEFT folder; returns the folder.

    ``adapter_model.safetensors`` holds ``base_model.model.<module>.lora_A.weight`` (rank, in) and
    ``lora_B.weight`` (out, rank) of every adapted layer, ``<module>`` being its module's name in
    transformers' model (``name_map.module``); ``adapter_config.json`` names the modules, rank,
    alpha and dropout, the ``base_model`` folder the adapters belong to and PEFT's ``task_type``,
    so ``peft.PeftModel.from_pretrained(base, folder)`` applies them to the base model. Adapters
    already merged into their kernels are not adapters any more: an error.
    """
    layers = lora_layers(model)
    if not layers:
        raise ValueError(f"{type(model).__name__} has no LoRA adapters to save")
    if any(layer.merged for _, layer in layers):
        raise ValueError("the adapters are merged into the kernels: unmerge them first")
    settings = {
        (layer.lora_a.get_value().shape[-1], layer.scaling, 0.0 if layer.dropout is None else layer.dropout.rate)
        for _, layer in layers
    }
    if len(settings) != 1:
        raise ValueError(
            f"the adapters differ in rank, scaling or dropout ({sorted(settings)}): one PEFT config cannot hold them"
        )
    ((rank, scaling, dropout),) = settings
    tensors, modules = {}, []
    for path, layer in layers:
        for checkpoint_module, index in _checkpoint_modules(name_map, path, layer):
            module = name_map.module(checkpoint_module)
            modules.append(module)
            for part, value in (("lora_A", layer.lora_a), ("lora_B", layer.lora_b)):
                array = value.get_value() if index is None else value.get_value()[index]
                tensors[f"base_model.model.{module}.{part}.weight"] = np.ascontiguousarray(
                    np.asarray(jax.device_get(array)).T
                )
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    _save_safetensors(tensors, folder / ADAPTER_FILE)
    config = {
        "peft_type": "LORA",
        "r": rank,
        "lora_alpha": scaling * rank,
        "lora_dropout": dropout,
        "target_modules": sorted(modules),
        "bias": "none",
        "fan_in_fan_out": False,
        "inference_mode": True,
        "base_model_name_or_path": str(base_model) if base_model else None,
        "task_type": task_type,
    }
    (folder / ADAPTER_CONFIG_FILE).write_text(json.dumps(config, indent=2) + "\n")
    return folder


# PEFT settings our LoRA layers cannot hold, refused when set: the field and what it asks for
_UNSUPPORTED = (
    ("use_dora", "DoRA's magnitude vectors"),
    ("modules_to_save", "fully trained copies of whole modules"),
    ("rank_pattern", "a rank per module"),
    ("alpha_pattern", "an alpha per module"),
    ("lora_bias", "a bias on lora_B"),
    ("layer_replication", "replicated layers"),
    ("target_parameters", "adapters on bare parameters"),
    ("trainable_token_indices", "trained rows of the embeddings"),
    ("alora_invocation_tokens", "activated LoRA"),
    ("use_qalora", "QA-LoRA"),
    ("use_bdlora", "block-diagonal LoRA"),
    ("arrow_config", "Arrow routing"),
    ("kasa_config", "KaSA"),
    ("monteclora_config", "MonteCLoRA"),
)
_ADAPTER_KEY = re.compile(r"^base_model\.model\.(?P<module>.+)\.lora_(?P<part>[AB])\.weight$")


@dataclasses.dataclass(frozen=True)
class PeftLora:
    """What our LoRA layers take from a PEFT ``adapter_config.json`` (``read_adapter_config``).

    ``alpha`` is in ``LoraConfig``'s convention, the scaling times the rank (rsLoRA's
    ``lora_alpha / sqrt(r)`` scaling included); ``target_modules`` is PEFT's: a regex of module
    names (``all-linear``: every linear layer), or names and name suffixes. ``narrowed``:
    ``layers_to_transform`` or ``exclude_modules`` leave some targeted modules without adapters.
    """

    rank: int
    alpha: float
    dropout: float
    target_modules: str | tuple[str, ...]
    narrowed: bool = False

    def _entries(self) -> tuple[str, ...]:
        return (self.target_modules,) if isinstance(self.target_modules, str) else self.target_modules

    def _picks(self, entry: str, module: str) -> bool:
        if isinstance(self.target_modules, str):  # PEFT's rule: a regex matches the whole name
            return entry == "all-linear" or re.fullmatch(entry, module) is not None
        return module == entry or module.endswith(f".{entry}")

    def targets(self, names: Sequence[str]) -> bool:
        """Whether ``target_modules`` picks a module known by any of ``names``."""
        return any(self._picks(entry, name) for entry in self._entries() for name in names)

    def unmatched(self, names: Sequence[str]) -> list[str]:
        """The ``target_modules`` entries (a regex is one) that pick none of ``names``."""
        return [entry for entry in self._entries() if not any(self._picks(entry, name) for name in names)]


def _number(config: dict[str, Any], key: str, path: Path, *, high: float | None = None) -> float:
    value = config.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CheckpointError(f"{path}: {key} must be a number, got {value!r}")
    if value < 0 or (high is not None and value >= high):
        raise CheckpointError(f"{path}: {key} must be >= 0" + (f" and < {high}" if high else "") + f", got {value!r}")
    return float(value)


def read_adapter_config(folder: str | Path) -> PeftLora:
    """The LoRA settings of the PEFT folder ``folder`` (``r``, ``lora_alpha``, ``use_rslora``,
    ``lora_dropout``, ``target_modules``).

    A ``CheckpointError`` names the folder or file that is not there, and the field of any setting
    our LoRA layers cannot hold: another ``peft_type``, ``bias`` other than ``none``, DoRA
    (``use_dora``), ``modules_to_save``, per-module ranks or alphas, and the other LoRA variants
    (``_UNSUPPORTED``). ``fan_in_fan_out`` changes nothing: PEFT stores ``nn.Linear`` adapters one way.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(
            f"adapter folder {folder} does not exist" if not folder.exists() else f"adapter folder {folder} is a file"
        )
    path = folder / ADAPTER_CONFIG_FILE
    try:
        config = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{folder} has no {ADAPTER_CONFIG_FILE}: not a PEFT adapter folder") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise CheckpointError(f"{path} cannot be read as JSON: {type(err).__name__}: {err}") from err
    if not isinstance(config, dict):
        raise CheckpointError(f"{path} must hold a JSON object, got {type(config).__name__}")
    if config.get("peft_type", "LORA") != "LORA":
        raise CheckpointError(f"{path}: peft_type is {config['peft_type']!r}; only LORA adapters load")
    if config.get("bias", "none") != "none":
        raise CheckpointError(f"{path}: bias={config['bias']!r} trains biases too; only bias='none' loads")
    for key, what in _UNSUPPORTED:
        if config.get(key):
            raise CheckpointError(f"{path}: {key}={config[key]!r} asks for {what}, which our LoRA layers cannot hold")
    rank = config.get("r")
    if isinstance(rank, bool) or not isinstance(rank, int) or rank < 1:
        raise CheckpointError(f"{path}: r must be a positive integer, got {rank!r}")
    alpha = _number(config, "lora_alpha", path)
    scaling = alpha / math.sqrt(rank) if config.get("use_rslora") else alpha / rank
    targets = config.get("target_modules")
    if isinstance(targets, list) and targets and all(isinstance(t, str) for t in targets):
        targets = tuple(targets)
    elif isinstance(targets, str) and targets:
        try:
            re.compile(targets)
        except re.error as err:
            raise CheckpointError(f"{path}: target_modules {targets!r} is not a regex: {err}") from err
    else:
        raise CheckpointError(f"{path}: target_modules must be a regex or a list of module names, got {targets!r}")
    return PeftLora(
        rank=rank,
        alpha=scaling * rank,
        dropout=_number(config, "lora_dropout", path, high=1.0) if "lora_dropout" in config else 0.0,
        target_modules=targets,
        narrowed=config.get("layers_to_transform") is not None or bool(config.get("exclude_modules")),
    )


def _adapter_file(folder: Path) -> Path:
    file = folder / ADAPTER_FILE
    if file.is_file():
        return file
    if (folder / ADAPTER_PICKLE_FILE).is_file():
        raise CheckpointError(
            f"{folder} holds its adapters as {ADAPTER_PICKLE_FILE} (a pickle), which is not read: save them as "
            f"{ADAPTER_FILE} (PEFT's save_pretrained does by default)"
        )
    raise CheckpointError(f"{folder} has no {ADAPTER_FILE}")


def load_adapters(
    model: nnx.Module, folder: str | Path, name_map: NameMap, *, rngs: nnx.Rngs | None = None
) -> LoraConfig:
    """Puts the LoRA adapters of the PEFT folder ``folder`` onto ``model`` (built, without adapters)
    and returns their ``LoraConfig``, whose ``target`` names exactly the adapted paths.

    ``folder`` is what ``save_adapters`` or PEFT's ``save_pretrained`` writes: ``adapter_config.json``
    (``read_adapter_config``) and ``adapter_model.safetensors``, whose
    ``base_model.model.<module>.lora_A.weight`` (rank, in) and ``lora_B.weight`` (out, rank) go onto
    the ``nnx.Linear`` that ``name_map`` calls ``<module>`` (transformers' spelling, ``name_map.module``,
    or the checkpoint's), in its dtype; ``rngs`` seeds the adapters' dropout. One ``CheckpointError``
    lists every problem: a ``target_modules`` entry or an adapted module with no linear layer of the
    model, a missing or mis-shaped ``lora_A`` / ``lora_B``, a targeted layer without adapters, a
    tensor that is not a LoRA matrix, a non-floating dtype.
    """
    folder = Path(folder)
    settings = read_adapter_config(folder)
    if lora_layers(model):
        raise ValueError(f"{type(model).__name__} has LoRA adapters already: load the folder's onto the bare model")
    # checkpoint module -> (model path, layer, layer index in a stacked linear or None)
    layers = {
        module: (path, layer, index)
        for path, layer in linear_layers(model)
        for module, index in _checkpoint_modules(name_map, path, layer)
    }
    names = {module: (name_map.module(module), module) for module in layers}  # both spellings of each
    file = _adapter_file(folder)
    with _open(file) as f:
        keys = list(f.keys())
    stored = _headers(dict.fromkeys(keys, file), keys)
    found: dict[str, dict[str, str]] = {}  # our module -> {"A" | "B": tensor name}
    strangers, homeless = [], set()
    for key in sorted(stored):
        match = _ADAPTER_KEY.match(key)
        if not match:
            strangers.append(key)
            continue
        module = name_map.canonical(match["module"] + ".weight").removesuffix(".weight")
        if module in layers:
            found.setdefault(module, {})[match["part"]] = key
        else:
            homeless.add(match["module"])
    model_name = type(model).__name__
    problems = []
    unmatched = settings.unmatched([name for pair in names.values() for name in pair])
    if unmatched:
        problems.append(f"no linear layer of {model_name} for target_modules {_listing(unmatched)}")
    if homeless:
        problems.append(f"adapters of module(s) {model_name} has no linear layer for: {_listing(sorted(homeless))}")
    if strangers:
        problems.append(f"tensor(s) that are not LoRA matrices: {_listing(strangers)}")
    if not settings.narrowed and settings.target_modules != "all-linear":  # each targeted layer has adapters
        bare = sorted(names[m][0] for m in layers if m not in found and settings.targets(names[m]))
        if bare:
            problems.append(f"targeted module(s) without adapters: {_listing(bare)}")
    misfits = []
    for module, parts in sorted(found.items()):
        in_features, out_features = layers[module][1].kernel.get_value().shape[-2:]
        for part, need in (("A", (settings.rank, in_features)), ("B", (out_features, settings.rank))):
            key = parts.get(part, f"base_model.model.{names[module][0]}.lora_{part}.weight")
            if part not in parts:
                misfits.append(f"missing tensor {key}")
                continue
            have, kind = stored[key]
            if have != need:
                misfits.append(f"{key} has shape {have}, the layer needs {need} (r={settings.rank})")
            if not kind.startswith(("F", "BF")):
                misfits.append(f"{key} is stored as {kind}, not a floating dtype")
    if misfits:
        problems.append(_listing(misfits, "; "))
    if not found and not problems:
        problems.append(f"{file.name} holds no adapters")
    if problems:
        raise CheckpointError(f"adapters {folder} do not fit {model_name}: " + "; ".join(problems))

    paths = sorted({layers[module][0] for module in found})
    target = "^(?:" + "|".join(re.escape(path) for path in paths) + ")$"
    config = LoraConfig(rank=settings.rank, alpha=settings.alpha, dropout=settings.dropout, target=target)
    apply_lora(model, config, rngs=nnx.Rngs(0) if rngs is None else rngs)
    adapted = dict(lora_layers(model))
    by_key = {key: (module, part) for module, parts in found.items() for part, key in parts.items()}
    values = {}  # (path, part) -> the adapter's array, filled one layer at a time for a stacked linear
    for key, tensor in _read(file, sorted(by_key)):
        module, part = by_key[key]
        path, _, index = layers[module]
        variable = adapted[path].lora_a if part == "A" else adapted[path].lora_b
        array = values.get((path, part), jnp.zeros_like(variable.get_value()))
        tensor = jnp.asarray(tensor.T, dtype=array.dtype)
        values[path, part] = tensor if index is None else array.at[index].set(tensor)
    for (path, part), array in values.items():
        (adapted[path].lora_a if part == "A" else adapted[path].lora_b).set_value(array)
    partial = sorted({layers[m][0] for m in layers if m not in found and layers[m][0] in adapted})
    if partial:  # a stacked linear has adapters in every layer: the folder's missing ones are zero (no change)
        log.info("adapters of %s are zero in the layers %s holds none for", ", ".join(partial), folder)
    log.info("loaded %d LoRA adapters (rank %d, alpha %g) from %s", len(found), settings.rank, settings.alpha, folder)
    return config


def add_adapters(model: nnx.Module, lora: LoraConfig, adapters: str | Path = "", *, rngs: nnx.Rngs) -> LoraConfig:
    """The adapters a run trains on ``model`` (a ``Pretrained`` model): those of the PEFT folder
    ``adapters`` when one is named (``Pretrained.load_adapters``; ``lora`` is then unused), else
    fresh ``lora`` ones (``apply_lora``). Returns their config."""
    if adapters:
        return model.load_adapters(adapters, rngs=rngs)  # type: ignore[attr-defined]
    apply_lora(model, lora, rngs=rngs)
    return lora


# --------------------------------------------------------------------------------------------
# The model-facing API


@dataclasses.dataclass(frozen=True)
class CheckpointFormat:
    """What a model class tells this module: its config conversions and name map."""

    from_hf: Callable[[dict[str, Any]], Any]
    to_hf: Callable[[Any], dict[str, Any]]
    name_map: Callable[[Any], NameMap]
    peft_task_type: str | None = None  # what PEFT calls the model's task (``CAUSAL_LM``), if any


class Pretrained:
    """``from_pretrained`` and ``save_pretrained`` for an NNX model class built as ``cls(config, rngs=...)``."""

    checkpoint_format: ClassVar[CheckpointFormat]

    @classmethod
    def from_pretrained(
        cls,
        folder: str | Path,
        *,
        dtype: Any = None,
        param_dtype: Any = None,
        config: Any = None,
        mesh: jax.sharding.Mesh | None = None,
        rules: LogicalRules = TRAINING,
    ) -> Any:
        """Loads a Hugging Face checkpoint folder (``config.json`` + safetensors, sharded or not).

        ``dtype`` (any spelling: ``"bfloat16"``, ``jnp.bfloat16``, ``np.dtype(...)``) sets the compute
        dtype and, unless ``param_dtype`` is given, the weights' dtype. ``config`` replaces the
        folder's ``config.json``. With a ``mesh`` every tensor is placed straight onto its sharding:
        its logical axes under the layout ``rules`` (``parallel.logical``; default: training's). A
        missing folder, config or safetensors file, a corrupt one, or a missing / unexpected /
        mis-shaped tensor is a ``CheckpointError`` naming it.
        """
        fmt = cls.checkpoint_format
        return load_pretrained(
            cls,
            folder,
            from_hf=fmt.from_hf,
            name_map=fmt.name_map,
            dtype=dtype,
            param_dtype=param_dtype,
            config=config,
            mesh=mesh,
            rules=rules,
        )

    def checkpoint_tensors(self) -> dict[str, np.ndarray]:
        """Every tensor ``save_pretrained`` writes, by checkpoint name, as host arrays in PyTorch layout."""
        named = _named(merged_state(self), self.checkpoint_format.name_map(self.config))  # type: ignore[attr-defined]
        return {name: _to_host(*entry) for name, entry in named.items()}

    def save_pretrained(self, folder: str | Path, *, max_shard_bytes: int = MAX_SHARD_BYTES) -> Path:
        """Writes ``config.json`` + safetensors that transformers loads, LoRA adapters folded into the
        kernels (the model itself is unchanged), sharded with an index past ``max_shard_bytes``."""
        fmt = self.checkpoint_format
        config = self.config  # type: ignore[attr-defined]
        return save_pretrained(
            merged_state(self),
            folder,
            hf_config=fmt.to_hf(config),
            name_map=fmt.name_map(config),
            max_shard_bytes=max_shard_bytes,
        )

    def load_adapters(self, folder: str | Path, *, rngs: nnx.Rngs | None = None) -> LoraConfig:
        """Puts the LoRA adapters of a PEFT folder (``adapter_config.json`` + ``adapter_model.safetensors``,
        as ``save_adapters`` or PEFT writes them) onto the model, unmerged (``load_adapters``); returns
        their ``LoraConfig``. What our LoRA layers cannot hold is a ``CheckpointError`` naming it."""
        return load_adapters(self, folder, self.checkpoint_format.name_map(self.config), rngs=rngs)  # type: ignore[attr-defined, arg-type]

    def save_adapters(self, folder: str | Path, base_model: str | Path = "") -> Path:
        """Writes the LoRA adapters alone as a PEFT folder (``save_adapters``) for the checkpoint
        folder ``base_model`` they adapt (empty: none, a model built from random weights); returns it."""
        fmt = self.checkpoint_format
        return save_adapters(self, folder, fmt.name_map(self.config), str(base_model), fmt.peft_task_type)  # type: ignore[attr-defined, arg-type]


def _save_safetensors(tensors: dict[str, np.ndarray], path: Path) -> None:
    """``save_file`` of ``tensors`` to ``path``; a full or failing disk is a ``DiskError`` naming the
    file and its bytes (safetensors reports the OS error only inside its own error's message)."""
    try:
        save_file(tensors, str(path), metadata={"format": "pt"})
    except Exception as err:
        code = re.search(r"\(os error (\d+)\)", str(err))
        if code is None or int(code.group(1)) not in DISK_ERRNOS:
            raise
        needed = sum(array.nbytes for array in tensors.values())
        raise DiskError(
            f"{path}: {os.strerror(int(code.group(1)))} while writing {needed:,} bytes; "
            "free space and export again (affgrasp train export) or run the same command"
        ) from err
