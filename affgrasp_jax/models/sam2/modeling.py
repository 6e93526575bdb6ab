"""The SAM 2 image model (transformers' ``Sam2Model`` without the video memory)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import nnx, struct

from affgrasp_jax.models import lora

from .config import LoraConfig, Sam2Config
from .mask_decoder import MaskDecoder
from .neck import VisionEncoder
from .prompt_encoder import NOT_A_POINT_LABEL, PositionalEmbedding, PromptEncoder, image_positional_embedding


@struct.dataclass
class Sam2Output:
    """Fields named and shaped as transformers' ``Sam2ImageSegmentationOutput``.

    ``pred_masks`` ``(b, p, m, 4h, 4w)`` low-resolution mask logits, ``iou_scores`` ``(b, p, m)``,
    ``object_score_logits`` ``(b, p, 1)``; ``image_embeddings`` is the (s0, s1, embedding) triple
    of ``Sam2Model.get_image_embeddings`` (NHWC, unlike transformers' NCHW).
    """

    pred_masks: jax.Array
    iou_scores: jax.Array
    object_score_logits: jax.Array
    image_embeddings: tuple[jax.Array, jax.Array, jax.Array]


def lora_pattern(cfg: LoraConfig) -> str:
    """The regex of the attention q/k/v projections that get adapters (fused ``qkv`` in Hiera)."""
    parts = []
    if cfg.image_encoder:
        parts.append(r"^vision_encoder/backbone/blocks/\d+/attn/qkv$")
    if cfg.mask_decoder:
        parts.append(r"^mask_decoder/transformer/.*/(q_proj|k_proj|v_proj)$")
    return "|".join(parts)


class Sam2Model(nnx.Module):
    """SAM 2 for images: Hiera + FPN encoder, prompt encoder, two-way mask decoder.

    Attribute paths equal transformers' parameter names (``vision_encoder.backbone.blocks.0...``),
    so ``from_pretrained`` reads a Hugging Face folder through the explicit map in ``params.py``.
    """

    def __init__(self, config: Sam2Config, *, rngs: nnx.Rngs):
        self.config = config
        self.shared_image_embedding = PositionalEmbedding(rngs, config.prompt_encoder)
        self.vision_encoder = VisionEncoder(rngs, config.vision)
        self.prompt_encoder = PromptEncoder(rngs, config.prompt_encoder)
        self.mask_decoder = MaskDecoder(rngs, config.mask_decoder)
        self.no_memory_embedding = nnx.Param(jnp.zeros((1, 1, config.vision.fpn_hidden_size)))
        if config.lora.rank:
            self._wrap_lora(rngs)

    def _wrap_lora(self, rngs: nnx.Rngs) -> None:
        cfg = self.config.lora
        lora.apply_lora(self, lora_pattern(cfg), rank=cfg.rank, alpha=cfg.alpha, rngs=rngs)

    def add_lora(self, cfg: LoraConfig, *, rngs: nnx.Rngs | None = None) -> None:
        """Wraps the q/k/v projections chosen by ``cfg`` with fresh (zero-effect) adapters."""
        if self.config.lora.rank:
            raise ValueError("this model already has LoRA adapters")
        if cfg.rank:
            self.config = dataclasses.replace(self.config, lora=cfg)
            self._wrap_lora(nnx.Rngs(0) if rngs is None else rngs)

    # ---------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, folder: str | Path, *, config: Sam2Config | None = None,
                        dtype: jnp.dtype | None = None) -> "Sam2Model":
        """Loads a transformers-format folder (``config.json`` + safetensors, sharded or not).

        ``config`` overrides what ``config.json`` says (for example to add LoRA); ``dtype`` casts
        the weights after loading. Missing, unexpected or mis-shaped tensors raise ``ValueError``.
        """
        from .params import load_pretrained

        return load_pretrained(cls, folder, config=config, dtype=dtype)

    def save_pretrained(self, folder: str | Path) -> Path:
        """Writes ``config.json`` + ``model.safetensors`` that transformers' ``Sam2Model`` loads.

        LoRA adapters are folded into the exported kernels; the model itself is left unchanged.
        """
        from .params import save_pretrained

        return save_pretrained(self, folder)

    # ---------------------------------------------------------------------------------------
    def get_image_embeddings(self, pixel_values: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(b, 3, H, W)`` normalised pixels -> (s0, s1, embedding) NHWC maps for the decoder.

        s0 and s1 are the two high-resolution FPN maps already projected by the decoder's
        ``conv_s0`` / ``conv_s1``; the embedding carries the "no memory" token.
        """
        expected = (3, self.config.vision.backbone.image_size, self.config.vision.backbone.image_size)
        if pixel_values.ndim != 4 or tuple(pixel_values.shape[1:]) != expected:
            raise ValueError(f"pixel_values must be (batch, {', '.join(map(str, expected))}), got {pixel_values.shape}")
        feat0, feat1, feat2 = self.vision_encoder(pixel_values)
        return (self.mask_decoder.conv_s0(feat0), self.mask_decoder.conv_s1(feat1),
                feat2 + self.no_memory_embedding[...])

    def __call__(self, pixel_values: jax.Array | None = None, input_points: jax.Array | None = None,
                 input_labels: jax.Array | None = None, input_boxes: jax.Array | None = None,
                 input_masks: jax.Array | None = None,
                 image_embeddings: tuple[jax.Array, jax.Array, jax.Array] | None = None,
                 multimask_output: bool = True, training: bool = False) -> Sam2Output:
        """Masks for prompts, as transformers' ``Sam2Model.forward``.

        ``input_points`` ``(b, p, n, 2)`` and ``input_boxes`` ``(b, p, 4)`` are pixel coordinates in
        the model's input frame (``processing.Sam2Processor`` rescales them); ``input_labels``
        ``(b, p, n)`` defaults to all positive. Give exactly one of ``pixel_values`` and
        ``image_embeddings``. ``training`` turns off the dynamic single-mask choice, as
        ``model.train()`` does in the reference.
        """
        if (pixel_values is None) == (image_embeddings is None):
            raise ValueError("give exactly one of pixel_values and image_embeddings")
        if image_embeddings is None:
            image_embeddings = self.get_image_embeddings(pixel_values)
        batch = image_embeddings[-1].shape[0]
        _check_prompts(batch, input_points, input_labels, input_boxes)
        if input_points is not None and input_labels is None:
            input_labels = jnp.ones(input_points.shape[:3], jnp.int32)
        if input_points is None and input_boxes is None:
            input_points = jnp.zeros((batch, 1, 1, 2), image_embeddings[-1].dtype)
            input_labels = jnp.full((batch, 1, 1), NOT_A_POINT_LABEL, jnp.int32)
        if input_masks is not None:
            expected = (batch, 1, *self.prompt_encoder.mask_input_size)
            if tuple(input_masks.shape) != expected:
                raise ValueError(f"input_masks must be {expected} mask logits, got {tuple(input_masks.shape)}")
        sparse, dense = self.prompt_encoder(input_points, input_labels, input_boxes, input_masks, batch)
        h, w = self.prompt_encoder.image_embedding_size
        image_pe = image_positional_embedding(self.shared_image_embedding, h, w)
        masks, iou, objectness = self.mask_decoder(
            image_embeddings[-1], image_pe, sparse, dense, (image_embeddings[0], image_embeddings[1]),
            multimask_output=multimask_output, training=training,
        )
        return Sam2Output(pred_masks=masks, iou_scores=iou, object_score_logits=objectness,
                          image_embeddings=tuple(image_embeddings))


def _check_prompts(batch: int, points: jax.Array | None, labels: jax.Array | None,
                   boxes: jax.Array | None) -> None:
    """Shape checks with messages that name the argument (jit sees only shapes, so this is cheap)."""
    if points is not None:
        if points.ndim != 4 or points.shape[0] != batch or points.shape[-1] != 2:
            raise ValueError(f"input_points must be (batch={batch}, objects, points, 2), got {tuple(points.shape)}")
        if labels is not None and tuple(labels.shape) != tuple(points.shape[:3]):
            raise ValueError(f"input_labels must be {tuple(points.shape[:3])}, got {tuple(labels.shape)}")
    elif labels is not None:
        raise ValueError("input_labels given without input_points")
    if boxes is not None:
        if boxes.ndim != 3 or boxes.shape[0] != batch or boxes.shape[-1] != 4:
            raise ValueError(f"input_boxes must be (batch={batch}, objects, 4), got {tuple(boxes.shape)}")
        if points is not None and points.shape[1] != boxes.shape[1]:
            raise ValueError(f"input_points has {points.shape[1]} objects per image but input_boxes has "
                             f"{boxes.shape[1]}")


__all__ = ["Sam2Model", "Sam2Output"]
