"""``Qwen2_5_VLForConditionalGeneration``: vision tower + text decoder + LM head, transformers' argument names.

Two ways to call it:
- eagerly, ``model(input_ids=..., attention_mask=..., pixel_values=..., image_grid_thw=...)``, which
  computes the host-side inputs (M-RoPE positions, vision layout) itself;
- jitted, ``prepare_inputs`` on the host once per batch, then the pure ``forward(graphdef, state,
  **inputs)`` under ``jax.jit`` (``image_grid_thw`` then need not be passed: its layout is in ``inputs``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from affgrasp_jax.models.hf_checkpoint import CheckpointFormat, Pretrained
from affgrasp_jax.parallel.logical import declare

from .config import Qwen2_5_VLConfig, from_hf_config, to_hf_config
from .params import Qwen2_5_VLNameMap
from .rope import get_rope_index
from .text import KVCache, TextModel
from .vision import VisionLayout, VisionTransformer, layout_as_arrays, vision_layout

# LoRA targets (``LoraConfig.target``): every projection of the text decoder, the vision tower frozen
TEXT_LORA_TARGET = r"^model/layers/(self_attn/(q|k|v|o)_proj|mlp/(gate|up|down)_proj)$"


@struct.dataclass
class CausalLMOutput:
    """``logits`` (B, T, vocab); ``hidden_states`` (embeddings + one per layer) on request; ``cache`` when given one."""

    logits: jax.Array
    hidden_states: tuple[jax.Array, ...] | None = None
    cache: KVCache | None = None
    rope_deltas: jax.Array | None = None


def _is_concrete(x: Any) -> bool:
    return x is not None and not isinstance(x, jax.core.Tracer)


def prepare_inputs(
    config: Qwen2_5_VLConfig,
    input_ids: Any,
    attention_mask: Any = None,
    image_grid_thw: Any = None,
) -> dict[str, Any]:
    """Host-side per-batch inputs: ``position_ids`` (3, B, S), ``rope_deltas`` (B, 1) and ``vision_layout``.

    Checks (in ``get_rope_index``) that the image-pad tokens match the grids, so that a mismatch is
    a clear error here rather than a wrong number inside jit.
    """
    ids = np.asarray(input_ids)
    if ids.ndim != 2:
        raise ValueError(f"input_ids must be (batch, length), got shape {ids.shape}")
    mask = np.ones_like(ids) if attention_mask is None else np.asarray(attention_mask)
    if mask.shape != ids.shape:
        raise ValueError(f"attention_mask shape {mask.shape} differs from input_ids shape {ids.shape}")
    vision = config.vision
    grids = None if image_grid_thw is None else np.asarray(image_grid_thw, np.int64).reshape(-1, 3)
    position_ids, deltas = get_rope_index(
        ids, grids, mask, image_token_id=config.image_token_id, spatial_merge_size=vision.spatial_merge_size
    )
    layout = None if grids is None or len(grids) == 0 else layout_as_arrays(vision_layout(grids, vision))
    return {
        "position_ids": jnp.asarray(position_ids, jnp.int32),
        "rope_deltas": jnp.asarray(deltas, jnp.int32),
        "vision_layout": layout,
    }


def scatter_image_features(
    embeds: jax.Array, input_ids: jax.Array, features: jax.Array, image_token_id: int
) -> jax.Array:
    """Puts image features, in order, at the image-pad tokens (row-major), as torch's ``masked_scatter``."""
    is_image = (input_ids == image_token_id).reshape(-1)
    slot = jnp.clip(jnp.cumsum(is_image) - 1, 0, features.shape[0] - 1)
    flat = jnp.where(is_image[:, None], features.astype(embeds.dtype)[slot], embeds.reshape(-1, embeds.shape[-1]))
    return flat.reshape(embeds.shape)


def vocab_logits(hidden: jax.Array, weight: jax.Array) -> jax.Array:
    """Logits ``hidden @ weight.T`` for a ``(vocab, hidden)`` matrix, accumulated in float32, in ``hidden``'s dtype."""
    return jnp.einsum("btd,vd->btv", hidden, weight.astype(hidden.dtype), preferred_element_type=jnp.float32).astype(
        hidden.dtype
    )


class LMHead(nnx.Module):
    """The untied output projection, ``weight`` ``(vocab, hidden)`` as the checkpoint stores it.

    Kept in that layout (unlike ``nnx.Linear``'s ``(in, out)`` kernels) because a decode step's
    few-row product with it runs about 1.5x faster on XLA:CPU than with the transposed matrix
    (measured at 32 x 512 x 32k), and the LM head is the largest product of a decode step.
    """

    def __init__(self, hidden: int, vocab: int, *, param_dtype, rngs: nnx.Rngs) -> None:
        self.weight = declare(
            nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (vocab, hidden), param_dtype)), "vocab", "embed"
        )

    def __call__(self, hidden: jax.Array) -> jax.Array:
        return vocab_logits(hidden, self.weight[...])


class Qwen2_5_VLForConditionalGeneration(nnx.Module, Pretrained):
    """Qwen2.5-VL with the checkpoint's module tree: ``visual``, ``model`` (text), ``lm_head``.

    ``from_pretrained`` / ``save_pretrained`` read and write Hugging Face folders
    (``models.hf_checkpoint``); every parameter declares its logical axes (``parallel.logical``).
    """

    checkpoint_format = CheckpointFormat(
        from_hf=from_hf_config,
        to_hf=to_hf_config,
        name_map=Qwen2_5_VLNameMap,
        peft_task_type="CAUSAL_LM",
    )

    def __init__(self, config: Qwen2_5_VLConfig, *, rngs: nnx.Rngs) -> None:
        self.config = config
        dtype, param_dtype = jnp.dtype(config.dtype), jnp.dtype(config.param_dtype)
        self.visual = VisionTransformer(
            config.vision, dtype=dtype, param_dtype=param_dtype, rngs=rngs, remat=config.remat, scan=config.scan_layers
        )
        self.model = TextModel(
            config.text, dtype=dtype, param_dtype=param_dtype, rngs=rngs, remat=config.remat, scan=config.scan_layers
        )
        t = config.text
        self.lm_head = (
            None
            if config.tie_word_embeddings
            else LMHead(t.hidden_size, t.vocab_size, param_dtype=param_dtype, rngs=rngs)
        )

    def get_image_features(self, pixel_values: jax.Array, vision_layout: VisionLayout) -> jax.Array:
        """Merged image tokens (sum of t*h*w/4 over images, out_hidden_size), images in order."""
        return self.visual(pixel_values, vision_layout)

    def __call__(
        self,
        input_ids: jax.Array,
        attention_mask: jax.Array | None = None,
        pixel_values: jax.Array | None = None,
        image_grid_thw: Any = None,
        position_ids: jax.Array | None = None,
        cache: KVCache | None = None,
        output_hidden_states: bool = False,
        vision_layout: VisionLayout | None = None,
        rope_deltas: jax.Array | None = None,
        logits_to_keep: int = 0,
        image_features: jax.Array | None = None,
    ) -> CausalLMOutput:
        """Logits of ``input_ids`` (B, T).

        ``attention_mask``: (B, T), or (B, cache length) when a ``cache`` is given. ``position_ids``:
        (3, B, T) M-RoPE ids (computed from the inputs when absent; required with a cache, see
        ``prepare_inputs`` and ``rope.continuation_position_ids``). ``vision_layout`` and
        ``rope_deltas`` are ``prepare_inputs``'s; under jit pass them instead of ``image_grid_thw``.
        ``logits_to_keep`` > 0 computes the logits of the last that many positions only (a prefill
        needs just the last one), as transformers' argument of that name.
        """
        if cache is not None and (attention_mask is None or position_ids is None):
            raise ValueError(
                "with a KV cache pass attention_mask over the cache length and position_ids (prepare_inputs)"
            )
        if attention_mask is None:
            attention_mask = jnp.ones(jnp.shape(input_ids), jnp.int32)
        needs_layout = pixel_values is not None and vision_layout is None
        if position_ids is None or needs_layout:
            if not all(_is_concrete(x) for x in (input_ids, attention_mask)) or (
                image_grid_thw is not None and not _is_concrete(image_grid_thw)
            ):
                raise ValueError("inside jit pass position_ids and vision_layout from prepare_inputs(...)")
            if needs_layout and image_grid_thw is None:
                raise ValueError("pixel_values need image_grid_thw")
            mask = attention_mask if cache is None else None
            prepared = prepare_inputs(self.config, input_ids, mask, image_grid_thw)
            position_ids = prepared["position_ids"] if position_ids is None else position_ids
            vision_layout = prepared["vision_layout"] if vision_layout is None else vision_layout
            rope_deltas = prepared["rope_deltas"] if rope_deltas is None else rope_deltas
        input_ids = jnp.asarray(input_ids)
        embeds = self.model.embed_tokens(input_ids)
        if pixel_values is not None:
            image_features = self.get_image_features(jnp.asarray(pixel_values), vision_layout)
        if image_features is not None:
            embeds = scatter_image_features(embeds, input_ids, image_features, self.config.image_token_id)
        hidden, all_hidden, new_cache = self.model(
            embeds, jnp.asarray(position_ids), jnp.asarray(attention_mask), cache, output_hidden_states
        )
        if logits_to_keep:
            hidden = hidden[:, -logits_to_keep:]
        logits = (
            vocab_logits(hidden, self.model.embed_tokens.weight[...]) if self.lm_head is None else self.lm_head(hidden)
        )
        return CausalLMOutput(logits=logits, hidden_states=all_hidden, cache=new_cache, rope_deltas=rope_deltas)


def forward(graphdef: nnx.GraphDef, *states: nnx.State, **inputs: Any) -> CausalLMOutput:
    """Pure forward over ``(graphdef, *states)`` (one state or the parts of a split), for ``jax.jit``.

    ``inputs`` are ``__call__``'s keyword arguments, with ``position_ids`` and ``vision_layout``
    from ``prepare_inputs``.
    """
    return nnx.merge(graphdef, *states)(**inputs)
