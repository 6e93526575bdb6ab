"""The Qwen2.5-VL vision tower: patch embedding, window/full attention blocks, 2x2 patch merger.

Several images of different sizes travel as one packed sequence of patches. Which patches attend
to which is described by a ``VisionLayout`` computed on the host from ``image_grid_thw``: the
patches are reordered so that every attention window is contiguous (as transformers does), and
each attention kind (windows, whole frames) is a set of segments gathered into a padded
(segments, max length) block, so attention costs the sum of squared segment lengths rather than
the square of the whole sequence.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from affgrasp_jax.models import stacked

from .config import VisionConfig
from .layers import GatedMLP, RMSNorm, linear, masked_softmax
from .rope import apply_rotary, vision_cos_sin


@struct.dataclass
class Segments:
    """Packed tokens grouped into segments: ``gather`` (S, L) token indices, ``valid`` (S, L), ``scatter`` (N,)."""

    gather: jax.Array
    valid: jax.Array
    scatter: jax.Array


@struct.dataclass
class VisionLayout:
    """Host-computed indices of one batch of images (see ``vision_layout``)."""

    order: jax.Array  # (N,) patch order with windows contiguous
    restore: jax.Array  # (N / merge^2,) merged-token order back to the image's raster order
    position_ids: jax.Array  # (N, 2) row/column of each reordered patch
    windows: Segments
    frames: Segments


def _segments(lengths: np.ndarray) -> Segments:
    lengths = lengths[lengths > 0]
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    width = int(lengths.max())
    offset = np.arange(width)[None, :]
    valid = offset < lengths[:, None]
    gather = np.where(valid, starts[:, None] + offset, 0)
    scatter = np.concatenate([s * width + np.arange(n) for s, n in enumerate(lengths)])
    return Segments(gather=gather.astype(np.int32), valid=valid, scatter=scatter.astype(np.int32))


def vision_layout(image_grid_thw: np.ndarray, cfg: VisionConfig) -> VisionLayout:
    """Reorder, restore, rotary positions and attention segments for images of grids (n, 3) = (t, h, w) patches."""
    grids = np.asarray(image_grid_thw, dtype=np.int64).reshape(-1, 3)
    merge = cfg.spatial_merge_size
    unit = merge * merge
    window = cfg.window_size // merge // cfg.patch_size  # window side in merged tokens
    if (grids[:, 1:] % merge).any() or (grids <= 0).any():
        raise ValueError(f"image_grid_thw {grids.tolist()}: h and w must be positive multiples of {merge}")
    window_index, window_lengths, positions, frame_lengths = [], [], [], []
    offset = 0
    for t, h, w in grids.tolist():
        mh, mw = h // merge, w // merge
        index = np.arange(t * mh * mw).reshape(t, mh, mw)
        nh, nw = -(-mh // window), -(-mw // window)
        padded = np.full((t, nh * window, nw * window), -1)
        padded[:, :mh, :mw] = index
        tiles = padded.reshape(t, nh, window, nw, window).transpose(0, 1, 3, 2, 4).reshape(t, nh * nw, -1)
        window_lengths.append((tiles >= 0).sum(-1).ravel() * unit)
        window_index.append(tiles[tiles >= 0] + offset)
        offset += t * mh * mw
        # row/column of every patch, merge x merge blocks contiguous (the order of pixel_values rows)
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        blocks = (mh, merge, mw, merge)
        hw = np.stack(
            [rows.reshape(blocks).transpose(0, 2, 1, 3).ravel(), cols.reshape(blocks).transpose(0, 2, 1, 3).ravel()], -1
        )
        positions.append(np.tile(hw, (t, 1)))
        frame_lengths.append(np.full(t, h * w))
    window_index = np.concatenate(window_index)
    order = (window_index[:, None] * unit + np.arange(unit)[None, :]).ravel()
    return VisionLayout(
        order=order.astype(np.int32),
        restore=np.argsort(window_index).astype(np.int32),
        position_ids=np.concatenate(positions)[order].astype(np.int32),
        windows=_segments(np.concatenate(window_lengths)),
        frames=_segments(np.concatenate(frame_lengths)),
    )


def segment_attention(q: jax.Array, k: jax.Array, v: jax.Array, segments: Segments, dtype) -> jax.Array:
    """Bidirectional attention within each segment of packed (N, H, D) tokens."""
    n, heads, dim = q.shape
    qs, ks, vs = (x[segments.gather] for x in (q, k, v))  # (S, L, H, D)
    scores = jnp.einsum("sqhd,skhd->shqk", qs, ks, preferred_element_type=jnp.float32) * dim**-0.5
    probs = masked_softmax(scores, segments.valid[:, None, None, :], dtype)
    out = jnp.einsum("shqk,skhd->sqhd", probs, vs, preferred_element_type=jnp.float32).astype(dtype)
    return out.reshape(-1, heads, dim)[segments.scatter]


# a block's attention of packed (N, H, D) queries, keys and values within its segments
Attend = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class VisionAttention(nnx.Module):
    def __init__(self, cfg: VisionConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.num_heads = cfg.num_heads
        kw = dict(bias=True, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.qkv = linear(cfg.hidden_size, 3 * cfg.hidden_size, axes=("vision_embed", "vision_heads"), **kw)
        self.proj = linear(cfg.hidden_size, cfg.hidden_size, axes=("vision_heads", "vision_embed"), **kw)

    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, attend: Attend) -> jax.Array:
        n = x.shape[0]
        q, k, v = jnp.moveaxis(self.qkv(x).reshape(n, 3, self.num_heads, -1), 1, 0)
        # rotary in float32, as transformers' apply_rotary_pos_emb_vision
        q = apply_rotary(q.astype(jnp.float32), cos, sin).astype(x.dtype)
        k = apply_rotary(k.astype(jnp.float32), cos, sin).astype(x.dtype)
        return self.proj(attend(q, k, v).reshape(n, -1))


class VisionBlock(nnx.Module):
    def __init__(self, cfg: VisionConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        self.norm1 = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)
        self.norm2 = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.attn = VisionAttention(cfg, **kw)
        self.mlp = GatedMLP(
            cfg.hidden_size, cfg.intermediate_size, axes=("vision_embed", "vision_mlp"), bias=True, **kw
        )

    def __call__(self, x: jax.Array, cos: jax.Array, sin: jax.Array, attend: Attend) -> jax.Array:
        x = x + self.attn(self.norm1(x), cos, sin, attend)
        return x + self.mlp(self.norm2(x))


class PatchMerger(nnx.Module):
    """RMSNorm, then each merge x merge block of patches concatenated -> Linear -> GELU -> Linear."""

    def __init__(self, cfg: VisionConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        width = cfg.hidden_size * cfg.spatial_merge_size**2
        self.ln_q = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps, param_dtype=param_dtype)
        kw = dict(bias=True, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.fc1 = linear(width, width, axes=("vision_embed", "vision_mlp"), **kw)
        self.fc2 = linear(width, cfg.out_hidden_size, axes=("vision_mlp", "embed"), **kw)
        self.width = width

    def __call__(self, x: jax.Array) -> jax.Array:
        x = self.ln_q(x).reshape(-1, self.width)
        return self.fc2(jax.nn.gelu(self.fc1(x), approximate=False))


class PatchEmbed(nnx.Module):
    """The Conv3d whose stride equals its kernel: one matmul over each flattened (C, T, P, P) patch."""

    def __init__(self, cfg: VisionConfig, *, dtype, param_dtype, rngs: nnx.Rngs) -> None:
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.proj = linear(cfg.patch_dim, cfg.hidden_size, axes=("patch", "vision_embed"), bias=False, **kw)

    def __call__(self, pixel_values: jax.Array) -> jax.Array:
        return self.proj(pixel_values)


class VisionTransformer(nnx.Module):
    """Maps packed ``pixel_values`` (N, C*T*P*P) to merged image tokens (N / merge^2, out_hidden_size)."""

    def __init__(
        self, cfg: VisionConfig, *, dtype, param_dtype, rngs: nnx.Rngs, remat: bool = False, scan: bool = True
    ) -> None:
        self.cfg = cfg
        self.remat, self.scan = remat, scan
        self.patch_embed = PatchEmbed(cfg, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.blocks = stacked.stack(
            lambda r: VisionBlock(cfg, dtype=dtype, param_dtype=param_dtype, rngs=r), cfg.depth, rngs
        )
        self.merger = PatchMerger(cfg, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.dtype = dtype

    def __call__(self, pixel_values: jax.Array, layout: VisionLayout) -> jax.Array:
        if pixel_values.ndim != 2 or pixel_values.shape[1] != self.cfg.patch_dim:
            raise ValueError(f"pixel_values must be (patches, {self.cfg.patch_dim}), got {pixel_values.shape}")
        if pixel_values.shape[0] != layout.order.shape[0]:
            raise ValueError(
                f"pixel_values has {pixel_values.shape[0]} patches, image_grid_thw describes {layout.order.shape[0]}"
            )
        x = self.patch_embed(pixel_values.astype(self.dtype))[layout.order]
        cos, sin = vision_cos_sin(layout.position_ids, self.cfg.head_dim, self.cfg.rope_theta)
        full = np.isin(np.arange(self.cfg.depth), self.cfg.fullatt_block_indexes)

        def body(block: VisionBlock, x: jax.Array, whole_frames: jax.Array) -> tuple[jax.Array, None]:
            # the blocks differ only in their attention's segments: one scanned block, the kind as data
            def attend(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
                return jax.lax.cond(
                    whole_frames,
                    lambda: segment_attention(q, k, v, layout.frames, x.dtype),
                    lambda: segment_attention(q, k, v, layout.windows, x.dtype),
                )

            return block(x, cos, sin, attend), None

        x, _ = stacked.scan(self.blocks, body, x, jnp.asarray(full), remat=self.remat, unroll=not self.scan)
        return self.merger(x)[layout.restore]


def layout_as_arrays(layout: VisionLayout) -> VisionLayout:
    """The layout with device arrays, ready to pass into a jitted function."""
    return jax.tree.map(jnp.asarray, layout)


__all__ = ["VisionTransformer", "VisionLayout", "Segments", "vision_layout", "layout_as_arrays", "segment_attention"]
