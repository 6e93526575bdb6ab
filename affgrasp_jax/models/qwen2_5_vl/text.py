"""The Qwen2 text decoder of Qwen2.5-VL: GQA attention with q/k/v bias, M-RoPE, SwiGLU, RMSNorm, KV cache."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx, struct

from .config import TextConfig
from .layers import GatedMLP, RMSNorm, linear, masked_softmax
from .rope import apply_rotary, mrope_cos_sin


@struct.dataclass
class KVCache:
    """Keys and values of every layer, (layers, B, max_len, kv_heads, head_dim), and the next write slot."""

    keys: jax.Array
    values: jax.Array
    index: jax.Array  # int32 scalar: slot where the next tokens are written

    @classmethod
    def init(cls, cfg: TextConfig, batch: int, max_len: int, dtype=jnp.float32) -> "KVCache":
        shape = (cfg.num_hidden_layers, batch, max_len, cfg.num_key_value_heads, cfg.head_dim)
        return cls(keys=jnp.zeros(shape, dtype), values=jnp.zeros(shape, dtype), index=jnp.zeros((), jnp.int32))


class Attention(nnx.Module):
    def __init__(self, cfg: TextConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.num_heads, self.num_kv, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.q_proj = linear(cfg.hidden_size, self.num_heads * self.head_dim, bias=True, **kw)
        self.k_proj = linear(cfg.hidden_size, self.num_kv * self.head_dim, bias=True, **kw)
        self.v_proj = linear(cfg.hidden_size, self.num_kv * self.head_dim, bias=True, **kw)
        self.o_proj = linear(self.num_heads * self.head_dim, cfg.hidden_size, bias=False, **kw)

    def __call__(
        self,
        x: jax.Array,
        cos: jax.Array,
        sin: jax.Array,
        mask: jax.Array,
        cached: tuple[jax.Array, jax.Array, int, jax.Array] | None,
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array] | None]:
        """``mask`` (B, T, K) says which of the K keys each of the T queries sees.

        ``cached`` = (keys, values of every layer, this layer's index, write slot): the new keys and
        values are written into the all-layer arrays in place, so a decode step moves only the new
        token's entries instead of copying the whole cache.
        """
        b, t, _ = x.shape
        q = apply_rotary(self.q_proj(x).reshape(b, t, self.num_heads, self.head_dim), cos, sin)
        k = apply_rotary(self.k_proj(x).reshape(b, t, self.num_kv, self.head_dim), cos, sin)
        v = self.v_proj(x).reshape(b, t, self.num_kv, self.head_dim)
        new_cache = None
        if cached is not None:
            all_k, all_v, layer, slot = cached
            zero = jnp.zeros((), jnp.int32)
            where = (jnp.asarray(layer, jnp.int32), zero, slot, zero, zero)
            all_k = jax.lax.dynamic_update_slice(all_k, k[None].astype(all_k.dtype), where)
            all_v = jax.lax.dynamic_update_slice(all_v, v[None].astype(all_v.dtype), where)
            new_cache = (all_k, all_v)
            k, v = all_k[layer].astype(x.dtype), all_v[layer].astype(x.dtype)
        groups = self.num_heads // self.num_kv
        q = q.reshape(b, t, self.num_kv, groups, self.head_dim)
        scores = jnp.einsum("btngd,bsnd->bngts", q, k, preferred_element_type=jnp.float32) * self.head_dim**-0.5
        probs = masked_softmax(scores, mask[:, None, None, :, :], x.dtype)
        out = jnp.einsum("bngts,bsnd->btngd", probs, v, preferred_element_type=jnp.float32).astype(x.dtype).reshape(b, t, -1)
        return self.o_proj(out), new_cache


class DecoderLayer(nnx.Module):
    def __init__(self, cfg: TextConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.self_attn = Attention(cfg, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.mlp = GatedMLP(cfg.hidden_size, cfg.intermediate_size, bias=False, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)

    def __call__(self, x, cos, sin, mask, cached):
        h, new_cache = self.self_attn(self.input_layernorm(x), cos, sin, mask, cached)
        x = x + h
        return x + self.mlp(self.post_attention_layernorm(x)), new_cache


class Embedding(nnx.Module):
    def __init__(self, vocab: int, dim: int, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.weight = nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (vocab, dim), param_dtype))
        self.dtype = dtype

    def __call__(self, ids: jax.Array) -> jax.Array:
        return self.weight[...][ids].astype(self.dtype)


class TextModel(nnx.Module):
    """Embeddings, decoder layers and the final norm (the checkpoint's ``model.*``)."""

    def __init__(self, cfg: TextConfig, *, dtype, param_dtype, rngs: nnx.Rngs, remat: bool = False) -> None:
        self.cfg = cfg
        self.dtype = dtype
        self.remat = remat
        self.embed_tokens = Embedding(cfg.vocab_size, cfg.hidden_size, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.layers = nnx.List(
            [DecoderLayer(cfg, dtype=dtype, param_dtype=param_dtype, rngs=rngs) for _ in range(cfg.num_hidden_layers)]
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
        """``attention_mask`` is (B, T) without a cache and (B, cache length) with one (1 = a real token)."""
        b, t, _ = inputs_embeds.shape
        start = jnp.zeros((), jnp.int32) if cache is None else cache.index
        query_slot = start + jnp.arange(t)
        key_slot = jnp.arange(attention_mask.shape[1])
        mask = (key_slot[None, None, :] <= query_slot[None, :, None]) & attention_mask.astype(bool)[:, None, :]
        cos, sin = mrope_cos_sin(position_ids, self.cfg.head_dim, self.cfg.rope_theta, self.cfg.mrope_section, self.dtype)
        x = inputs_embeds
        hidden = [x] if output_hidden_states else None
        keys, values = (None, None) if cache is None else (cache.keys, cache.values)
        run = _run_layer_remat if self.remat else _run_layer
        for i, layer in enumerate(self.layers):
            cached = None if cache is None else (keys, values, i, start)
            x, kv = run(layer, x, cos, sin, mask, cached)
            if kv is not None:
                keys, values = kv
            if hidden is not None:
                hidden.append(x)
        x = self.norm(x)
        if hidden is not None:
            hidden[-1] = x  # transformers reports the last layer's output after the final norm
        new_cache = None if cache is None else KVCache(keys=keys, values=values, index=start + t)
        return x, None if hidden is None else tuple(hidden), new_cache


def _run_layer(layer: DecoderLayer, x, cos, sin, mask, cached):
    return layer(x, cos, sin, mask, cached)


def _run_layer_remat(layer: DecoderLayer, x, cos, sin, mask, cached):
    """The layer as a pure ``jax.checkpoint`` function of its state.

    State changed inside the checkpoint could not be written back, so layers holding RNG state
    (LoRA adapters with dropout) are refused.
    """
    graphdef, rng_state, state = nnx.split(layer, nnx.RngState, ...)
    if nnx.to_flat_state(rng_state):
        raise ValueError("remat does not support layers with RNG state (LoRA dropout > 0): set dropout=0 or remat=False")
    return jax.checkpoint(lambda s, *args: nnx.merge(graphdef, rng_state, s)(*args))(state, x, cos, sin, mask, cached)
