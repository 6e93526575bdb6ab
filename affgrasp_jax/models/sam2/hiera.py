"""Hiera image encoder (transformers' ``Sam2HieraDetModel``), channels-last.

Stages of multi-scale blocks: windowed or global attention, and at the first block of each
pooling stage the queries are max-pooled (stride 2), halving the map and doubling the width.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from affgrasp_jax.models import stacked
from affgrasp_jax.parallel.logical import declare

from .config import HieraConfig
from .layers import FeedForward, attention, bicubic_matrix, conv, gelu, layer_norm, linear, max_pool


def window_partition(x: jax.Array, window: int) -> tuple[jax.Array, tuple[int, int]]:
    """``(b, h, w, c)`` -> ``(b * windows, window, window, c)``, zero-padding the bottom/right."""
    b, h, w, c = x.shape
    ph, pw = (-h) % window, (-w) % window
    x = jnp.pad(x, ((0, 0), (0, ph), (0, pw), (0, 0)))
    hp, wp = h + ph, w + pw
    x = x.reshape(b, hp // window, window, wp // window, window, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(-1, window, window, c), (hp, wp)


def window_unpartition(windows: jax.Array, window: int, padded: tuple[int, int], size: tuple[int, int]) -> jax.Array:
    """Inverse of ``window_partition``: reassemble the map and crop the padding."""
    hp, wp = padded
    nh, nw = hp // window, wp // window
    b = windows.shape[0] // (nh * nw)
    x = windows.reshape(b, nh, nw, window, window, -1).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, hp, wp, -1)[:, : size[0], : size[1]]


class MultiScaleAttention(nnx.Module):
    """Attention with a fused ``qkv`` projection and optional query pooling."""

    def __init__(
        self,
        dim: int,
        dim_out: int,
        num_heads: int,
        query_stride: int | None,
        *,
        dtype: Any,
        param_dtype: Any,
        rngs: nnx.Rngs,
    ):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.qkv = linear(dim, 3 * dim_out, axes=("sam_embed", "sam_heads"), **kw)
        self.proj = linear(dim_out, dim_out, axes=("sam_heads", "sam_embed"), **kw)
        self.num_heads = num_heads
        self.query_stride = query_stride
        self.scale = (dim_out // num_heads) ** -0.5

    def __call__(self, x: jax.Array) -> jax.Array:
        n, h, w, _ = x.shape
        qkv = self.qkv(x).reshape(n, h * w, 3, self.num_heads, -1)
        query = qkv[:, :, 0]
        if self.query_stride:
            query = max_pool(query.reshape(n, h, w, -1), self.query_stride)
            h, w = query.shape[1:3]
            query = query.reshape(n, h * w, self.num_heads, -1)
        key, value = (qkv[:, :, i].transpose(0, 2, 1, 3) for i in (1, 2))
        out = attention(query.transpose(0, 2, 1, 3), key, value, self.scale)
        return self.proj(out.transpose(0, 2, 1, 3).reshape(n, h, w, -1))


class MultiScaleBlock(nnx.Module):
    """One Hiera block: (windowed) attention with a residual, then an MLP with a residual.

    ``window_size`` is the stage's attention window; a global-attention block is called with
    ``global_attention=True``.
    """

    def __init__(
        self,
        cfg: HieraConfig,
        stage: int,
        index_in_stage: int,
        *,
        dtype: Any,
        param_dtype: Any,
        rngs: nnx.Rngs,
    ):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        first_of_stage = stage > 0 and index_in_stage == 0
        self.dim = cfg.embed_dim_per_stage[stage - 1] if first_of_stage else cfg.embed_dim_per_stage[stage]
        self.dim_out = cfg.embed_dim_per_stage[stage]
        self.window_size = cfg.window_size_per_stage[stage - 1] if first_of_stage else cfg.window_size_per_stage[stage]
        self.query_stride = cfg.query_stride if first_of_stage and stage <= cfg.num_query_pool_stages else None
        self.layer_norm1 = layer_norm(self.dim, cfg.layer_norm_eps, **kw)
        self.attn = MultiScaleAttention(
            self.dim, self.dim_out, cfg.num_attention_heads_per_stage[stage], self.query_stride, **kw
        )
        self.layer_norm2 = layer_norm(self.dim_out, cfg.layer_norm_eps, **kw)
        self.mlp = FeedForward(self.dim_out, int(self.dim_out * cfg.mlp_ratio), self.dim_out, 2, activation=gelu, **kw)
        if self.dim != self.dim_out:
            self.proj = linear(self.dim, self.dim_out, axes=("sam_embed", "sam_mlp"), **kw)

    def __call__(self, x: jax.Array, global_attention: bool = False) -> jax.Array:
        residual = x
        x = self.layer_norm1(x)
        if self.dim != self.dim_out:
            residual = self.proj(x)
            if self.query_stride:
                residual = max_pool(residual, self.query_stride)
        window = 0 if global_attention else self.window_size
        if window:
            size = x.shape[1:3]
            x, padded = window_partition(x, window)
        x = self.attn(x)
        if window:
            if self.query_stride:
                # The pooled windows tile the pooled map (padded to a multiple of the new window).
                window //= self.query_stride
                size = residual.shape[1:3]
                padded = (size[0] + (-size[0]) % window, size[1] + (-size[1]) % window)
            x = window_unpartition(x, window, padded, size)
        x = residual + x
        return x + self.mlp(self.layer_norm2(x))


class PatchEmbeddings(nnx.Module):
    """The strided stem convolution (``projection``), NCHW pixels in, NHWC features out."""

    def __init__(self, cfg: HieraConfig, *, dtype: Any, param_dtype: Any, rngs: nnx.Rngs):
        self.projection = conv(
            cfg.num_channels,
            cfg.hidden_size,
            cfg.patch_kernel_size,
            cfg.patch_stride,
            cfg.patch_padding,
            dtype=dtype,
            param_dtype=param_dtype,
            rngs=rngs,
        )

    def __call__(self, pixel_values: jax.Array) -> jax.Array:
        return self.projection(jnp.transpose(pixel_values, (0, 2, 3, 1)))


class HieraBackbone(nnx.Module):
    """Patch embedding + position embeddings + blocks; returns the output of every stage."""

    def __init__(self, cfg: HieraConfig, *, dtype: Any, param_dtype: Any, rngs: nnx.Rngs):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.patch_embed = PatchEmbeddings(cfg, **kw)
        bh, bw = cfg.window_positional_embedding_background_size
        window = cfg.window_size_per_stage[0]
        grid = ("one", "sam_embed", "conv_window", "conv_window")
        self.pos_embed = declare(nnx.Param(jnp.zeros((1, cfg.hidden_size, bh, bw), param_dtype)), *grid)
        self.pos_embed_window = declare(nnx.Param(jnp.zeros((1, cfg.hidden_size, window, window), param_dtype)), *grid)
        self.dtype = dtype
        # a stage's blocks share their shapes but for its first (which pools and widens): each
        # run of equal blocks is one stacked module, its global-attention blocks marked as data
        runs, run_global, run_ends_stage = [], [], []
        block = 0
        for stage, count in enumerate(cfg.blocks_per_stage):
            for start, length in ((0, 1), (1, count - 1)) if stage > 0 else ((0, count),):
                if length <= 0:
                    continue

                def make(r: nnx.Rngs, stage: int = stage, start: int = start) -> MultiScaleBlock:
                    return MultiScaleBlock(cfg, stage, start, **(kw | {"rngs": r}))

                runs.append(stacked.stack(make, length, rngs, first=block))
                run_global.append(tuple(b in cfg.global_attention_blocks for b in range(block, block + length)))
                run_ends_stage.append(start + length == count)
                block += length
        self.blocks = nnx.List(runs)
        self.run_global, self.run_ends_stage = tuple(run_global), tuple(run_ends_stage)

    def position_embedding(self, h: int, w: int) -> jax.Array:
        """Background embedding resized bicubically to ``(h, w)`` plus the tiled window embedding."""
        background = self.pos_embed[...][0].astype(self.dtype)  # (c, bh, bw)
        dtype = background.dtype
        rows = jnp.asarray(bicubic_matrix(background.shape[1], h), dtype)
        cols = jnp.asarray(bicubic_matrix(background.shape[2], w), dtype)
        pos = jnp.einsum("yh,chw,xw->yxc", rows, background, cols)
        window = jnp.transpose(self.pos_embed_window[...][0].astype(self.dtype), (1, 2, 0))
        reps = (h // window.shape[0], w // window.shape[1], 1)
        return pos + jnp.tile(window, reps)

    def __call__(self, pixel_values: jax.Array) -> list[jax.Array]:
        x = self.patch_embed(pixel_values)
        x = x + self.position_embedding(x.shape[1], x.shape[2])[None]
        stages = []
        for run, kinds, ends_stage in zip(self.blocks, self.run_global, self.run_ends_stage):
            if len(kinds) == 1:  # one block, which may pool and widen the map: the map is data, not carry
                _, x = stacked.scan(run, lambda b, _, x, g=kinds[0]: (None, b(x, global_attention=g)), None, x[None])
                x = x[0]
            else:
                x, _ = stacked.scan(run, _block_body(kinds), x, jnp.asarray(kinds))
            if ends_stage:
                stages.append(x)
        return stages


def _block_body(kinds: tuple[bool, ...]) -> Any:
    """The scanned body of a run of equal blocks whose global-attention ones are ``kinds``: a
    switch between the two attentions only where the run holds both."""
    if len(set(kinds)) == 1:
        return lambda block, x, _: (block(x, global_attention=kinds[0]), None)

    def body(block: MultiScaleBlock, x: jax.Array, is_global: jax.Array) -> tuple[jax.Array, None]:
        return nnx.cond(
            is_global, lambda b, x: b(x, global_attention=True), lambda b, x: b(x, global_attention=False), block, x
        ), None

    return body
