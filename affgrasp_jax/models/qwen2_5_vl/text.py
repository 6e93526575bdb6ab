"""The Qwen2 text decoder of Qwen2.5-VL: GQA attention with q/k/v bias, M-RoPE, SwiGLU, RMSNorm, KV cache."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from affgrasp_jax.models import stacked
from affgrasp_jax.parallel.logical import declare, pin

from .config import TextConfig
from .layers import GatedMLP, RMSNorm, linear, masked_softmax
from .rope import apply_rotary, mrope_cos_sin


@struct.dataclass
class SharedPrefix:
    """Keys and values of B prompts, each shared by ``group`` consecutive rows of a decode cache.

    A GRPO rollout decodes G samples of every prompt: the prompt's keys and values are kept once
    per prompt (``(layers, B, kv_heads, prompt_len, head_dim)``) instead of G times, so the cache
    is smaller and every decode step reads the prompt part once per group. ``mask`` ``(B,
    prompt_len)`` is 1 on the prompt's real (not padding) tokens. Inside a layer ``keys`` and
    ``values`` are that layer's ``(B, kv_heads, prompt_len, head_dim)``.
    """

    keys: jax.Array
    values: jax.Array
    mask: jax.Array
    group: int = struct.field(pytree_node=False)


@struct.dataclass
class KVCache:
    """Keys and values of every layer and the next write slot.

    ``(layers, B, kv_heads, max_len, head_dim)``, stacked like the layers that write them: head-major,
    so that a decode step's attention reads each head's keys as one contiguous block. A layer writes
    its new tokens into the stacked array in place (the array travels through the layers' scan).
    ``prefix``, when set, holds keys and values every row also attends to, before its own slots
    (the prompts of a group rollout).
    """

    keys: jax.Array
    values: jax.Array
    index: jax.Array  # int32 scalar: slot where the next tokens are written
    prefix: SharedPrefix | None = None

    @classmethod
    def init(
        cls, cfg: TextConfig, batch: int, max_len: int, dtype=jnp.float32, prefix: SharedPrefix | None = None
    ) -> "KVCache":
        shape = (cfg.num_hidden_layers, batch, cfg.num_key_value_heads, max_len, cfg.head_dim)
        return cls(
            keys=jnp.zeros(shape, dtype), values=jnp.zeros(shape, dtype), index=jnp.zeros((), jnp.int32), prefix=prefix
        )

    @property
    def max_len(self) -> int:
        """Slots per row (not counting a shared prefix)."""
        return self.keys[0].shape[2]  # layer 0's, stacked or not

    def unstack(self) -> "KVCache":
        """This cache with its layers' keys and values (its prefix's too) as arrays of their own
        (``stacked.Unstacked``), for unrolled layers that read and write them inside a loop of
        their own (``stacked.unstack``); ``restack`` turns it back."""

        rows, prefix = stacked.Unstacked.rows, self.prefix
        if prefix is not None:
            prefix = prefix.replace(keys=rows(prefix.keys), values=rows(prefix.values))
        return self.replace(keys=rows(self.keys), values=rows(self.values), prefix=prefix)

    def restack(self) -> "KVCache":
        """``unstack``'s cache stacked again (without its prefix)."""
        return self.replace(keys=jnp.stack(self.keys.layers), values=jnp.stack(self.values.layers), prefix=None)


@struct.dataclass
class LayerCache:
    """One layer's view of a ``KVCache``: the stacked key/value arrays, this layer's index in them,
    the write slot and this layer's shared prefix."""

    keys: jax.Array
    values: jax.Array
    layer: jax.Array | None  # None: ``keys`` and ``values`` are this layer's own (``KVCache.unstack``)
    slot: jax.Array
    prefix: SharedPrefix | None


class Attention(nnx.Module):
    def __init__(self, cfg: TextConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.num_heads, self.num_kv, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.q_proj = linear(cfg.hidden_size, self.num_heads * self.head_dim, axes=("embed", "heads"), bias=True, **kw)
        self.k_proj = linear(cfg.hidden_size, self.num_kv * self.head_dim, axes=("embed", "kv_heads"), bias=True, **kw)
        self.v_proj = linear(cfg.hidden_size, self.num_kv * self.head_dim, axes=("embed", "kv_heads"), bias=True, **kw)
        self.o_proj = linear(self.num_heads * self.head_dim, cfg.hidden_size, axes=("heads", "embed"), bias=False, **kw)

    def __call__(
        self,
        x: jax.Array,
        cos: jax.Array,
        sin: jax.Array,
        mask: jax.Array,
        cached: LayerCache | None,
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array] | None]:
        """``mask`` (B, T, K) says which of the K keys (own cache slots, or the T inputs) each query sees.

        With ``cached`` the new keys and values are written at its slot into this layer's part of
        the stacked arrays, which are returned; queries see the shared prefix (if any), then the
        own slots.
        """
        b, t, _ = x.shape
        q = apply_rotary(self.q_proj(x).reshape(b, t, self.num_heads, self.head_dim), cos, sin)
        k = apply_rotary(self.k_proj(x).reshape(b, t, self.num_kv, self.head_dim), cos, sin).transpose(0, 2, 1, 3)
        v = self.v_proj(x).reshape(b, t, self.num_kv, self.head_dim).transpose(0, 2, 1, 3)
        q = pin(q, "batch", "length", "heads", "head_dim")
        k, v = (pin(a, "batch", "kv_heads", "length", "head_dim") for a in (k, v))
        new_cache = prefix = None
        if cached is not None:
            zero = jnp.zeros((), jnp.int32)
            own = cached.layer is None
            where = (zero, zero, cached.slot, zero) if own else (cached.layer, zero, zero, cached.slot, zero)
            k, v = (a if own else a[None] for a in (k, v))
            keys = jax.lax.dynamic_update_slice(cached.keys, k.astype(cached.keys.dtype), where)
            values = jax.lax.dynamic_update_slice(cached.values, v.astype(cached.values.dtype), where)
            new_cache = (keys, values)
            if own:
                k, v = keys, values
            else:
                k = jax.lax.dynamic_index_in_dim(keys, cached.layer, keepdims=False)
                v = jax.lax.dynamic_index_in_dim(values, cached.layer, keepdims=False)
            prefix = cached.prefix
        q = q.reshape(b, t, self.num_kv, self.num_heads // self.num_kv, self.head_dim)
        out = grouped_attention(q, k.astype(x.dtype), v.astype(x.dtype), mask, self.head_dim**-0.5, prefix)
        return self.o_proj(out.reshape(b, t, -1)), new_cache


def grouped_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array, scale: float, prefix: SharedPrefix | None = None
) -> jax.Array:
    """Softmax attention of GQA queries (B, T, kv, groups, D) over head-major keys/values (B, kv, K, D).

    ``mask`` (B, T, K). With a ``prefix`` every row also attends to its group's prefix: the scores
    of both parts share one softmax, so this equals attention over the concatenated keys, while
    the prefix is read once per group (the G rows' queries in one matmul). Scores and softmax in
    float32; the probability-value products in the value dtype (XLA:CPU runs a bfloat16 batched
    dot with a float32 result only when it fuses it, and decode's small products it does not).
    The probability-value products yield their batch axes (rows, kv heads) first and the small
    result is transposed after: asked for (B, T, kv, ...) directly, XLA:CPU copies the whole value
    cache of every layer transposed at each decode step. Returns (B, T, kv, groups, D) in the
    value dtype.
    """
    scores = jnp.einsum("btngd,bnsd->bngts", q, k, preferred_element_type=jnp.float32) * scale
    mask = mask[:, None, None]
    if prefix is None:
        return jnp.einsum("bngts,bnsd->bngtd", masked_softmax(scores, mask, v.dtype), v).transpose(0, 3, 1, 2, 4)
    group = prefix.group
    b, t, n, g, d = q.shape
    grouped = q.reshape(b // group, group, t, n, g, d)
    pscores = jnp.einsum(
        "bGtngd,bnpd->bGngtp", grouped, prefix.keys.astype(q.dtype), preferred_element_type=jnp.float32
    )
    plen = pscores.shape[-1]
    pscores = pscores.reshape(b, n, g, t, plen) * scale
    pmask = jnp.broadcast_to(
        jnp.repeat(prefix.mask.astype(bool), group, axis=0)[:, None, None, None], (b, 1, 1, t, plen)
    )
    probs = masked_softmax(
        jnp.concatenate([pscores, scores], axis=-1),
        jnp.concatenate([pmask, jnp.broadcast_to(mask, (b, 1, 1, t, mask.shape[-1]))], -1),
        v.dtype,
    )
    pprobs = probs[..., :plen].reshape(b // group, group, n, g, t, plen)
    out = jnp.einsum("bngts,bnsd->bngtd", probs[..., plen:], v).transpose(0, 3, 1, 2, 4)
    shared = jnp.einsum("bGngtp,bnpd->bnGgtd", pprobs, prefix.values.astype(v.dtype)).transpose(0, 2, 4, 1, 3, 5)
    out = out.astype(jnp.float32) + shared.reshape(out.shape).astype(jnp.float32)
    return out.astype(v.dtype)


class DecoderLayer(nnx.Module):
    def __init__(self, cfg: TextConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.self_attn = Attention(cfg, **kw)
        self.mlp = GatedMLP(cfg.hidden_size, cfg.intermediate_size, axes=("embed", "mlp"), bias=False, **kw)
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)

    def __call__(self, x, cos, sin, mask, cached):
        h, new_cache = self.self_attn(self.input_layernorm(x), cos, sin, mask, cached)
        x = x + h
        return x + self.mlp(self.post_attention_layernorm(x)), new_cache


class Embedding(nnx.Module):
    def __init__(self, vocab: int, dim: int, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.weight = declare(
            nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (vocab, dim), param_dtype)), "vocab", "embed"
        )
        self.dtype = dtype

    def __call__(self, ids: jax.Array) -> jax.Array:
        return self.weight[...][ids].astype(self.dtype)


class TextModel(nnx.Module):
    """Embeddings, decoder layers and the final norm (the checkpoint's ``model.*``).

    The layers are stacked (``models.stacked``) and run by one scan; ``scan=False`` unrolls that
    loop (the same computation and parameters). ``remat`` recomputes each layer's activations in
    the backward pass.
    """

    def __init__(
        self, cfg: TextConfig, *, dtype, param_dtype, rngs: nnx.Rngs, remat: bool = False, scan: bool = True
    ) -> None:
        self.cfg = cfg
        self.dtype = dtype
        self.remat, self.scan = remat, scan
        self.embed_tokens = Embedding(cfg.vocab_size, cfg.hidden_size, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.layers = stacked.stack(
            lambda r: DecoderLayer(cfg, dtype=dtype, param_dtype=param_dtype, rngs=r), cfg.num_hidden_layers, rngs
        )
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)

    def __call__(
        self,
        inputs_embeds: jax.Array,
        position_ids: jax.Array,
        attention_mask: jax.Array,
        cache: KVCache | None = None,
        output_hidden_states: bool = False,
    ) -> tuple[jax.Array, tuple[jax.Array, ...] | None, KVCache | None]:
        """``attention_mask`` is (B, T) without a cache and (B, ``cache.max_len``) with one (1 = a real token).

        A cache's shared prefix brings its own mask; ``attention_mask`` covers the rows' own slots.
        """
        b, t, _ = inputs_embeds.shape
        start = jnp.zeros((), jnp.int32) if cache is None else cache.index
        query_slot = start + jnp.arange(t)
        key_slot = jnp.arange(attention_mask.shape[1])
        mask = (key_slot[None, None, :] <= query_slot[None, :, None]) & attention_mask.astype(bool)[:, None, :]
        cos, sin = mrope_cos_sin(
            position_ids, self.cfg.head_dim, self.cfg.rope_theta, self.cfg.mrope_section, self.dtype
        )
        prefix = None if cache is None else cache.prefix
        # numpy: an unrolled layer's index is a constant, which picks its own arrays of an unstacked cache
        layer_ids = np.arange(self.cfg.num_hidden_layers, dtype=np.int32)
        prefixes = None if prefix is None else (prefix.keys, prefix.values)
        own_arrays = cache is not None and isinstance(cache.keys, stacked.Unstacked)  # KVCache.unstack's

        def body(layer: DecoderLayer, carry, xs):
            x, kv = carry
            x = pin(x, "batch", "length", "embed")
            i, layer_prefix = xs
            cached = None
            if kv is not None:
                view = None if layer_prefix is None else prefix.replace(keys=layer_prefix[0], values=layer_prefix[1])
                if own_arrays:
                    cached = LayerCache(keys=kv[0][i], values=kv[1][i], layer=None, slot=start, prefix=view)
                else:
                    cached = LayerCache(keys=kv[0], values=kv[1], layer=i, slot=start, prefix=view)
            x, written = layer(x, cos, sin, mask, cached)
            if own_arrays:
                written = tuple(part.replace_layer(i, new) for part, new in zip(kv, written))
            x = pin(x, "batch", "length", "embed")
            return (x, written), x if output_hidden_states else None

        kv = None if cache is None else (cache.keys, cache.values)
        (x, kv), hidden = stacked.scan(
            self.layers, body, (inputs_embeds, kv), (layer_ids, prefixes), remat=self.remat, unroll=not self.scan
        )
        x = self.norm(x)
        if output_hidden_states:
            # transformers reports the last layer's output after the final norm
            hidden = (inputs_embeds, *(hidden[i] for i in range(hidden.shape[0] - 1)), x)
        new_cache = None if cache is None else cache.replace(keys=kv[0], values=kv[1], index=start + t)
        return x, hidden, new_cache
