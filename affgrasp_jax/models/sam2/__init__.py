"""SAM 2 (image model) in Flax NNX: Hiera encoder, prompt encoder, mask decoder, HF weights."""

from .config import Sam2Config
from .modeling import Sam2Model, Sam2Output

__all__ = ["Sam2Config", "Sam2Model", "Sam2Output"]
