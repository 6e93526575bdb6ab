"""grain pipelines over a ``Subset``: static-shape numpy batches, sharded, shuffled, resumable.

Order of the steps: shard the sample indices by process, shuffle (a new order each epoch, fixed
by the seed), repeat for the epochs, read and resize each sample, drop the broken ones, batch.
Every batch has the same shapes; when the last one is short it is padded and its ``valid``
vector marks the real rows. The iterator's ``get_state()``/``set_state()`` resume a run exactly.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import grain
import numpy as np

from affgrasp_jax.config import DataConfig
from affgrasp_jax.data.ragnet import Subset
from affgrasp_jax.data.sample import DataError

Example = dict[str, np.ndarray]

# Threads that read and decode samples ahead of the consumer (cv2 releases the GIL).
READ_THREADS = 4
PREFETCH_BUFFER = 64


class SubsetSource:
    """grain random-access source: sample ``i`` of a subset as arrays at their original size.

    A sample that fails to load is counted in ``subset.skips`` and comes back as ``None``,
    grain's marker of a filtered-out element, which the pipeline drops.
    """

    def __init__(self, subset: Subset):
        self.subset = subset

    def __len__(self) -> int:
        return len(self.subset)

    def __getitem__(self, index: int) -> Example | None:
        loaded = self.subset.load(int(index))
        if loaded is None:
            return None
        return {"image": loaded.image, "mask": loaded.mask, "index": np.int32(index)}

    def __repr__(self) -> str:
        return f"SubsetSource({self.subset.name}, {len(self.subset)} samples)"


def resize_example(example: Example, image_size: int) -> Example:
    """Image resized bicubically and mask by nearest neighbour to ``image_size`` squared."""
    height, width = example["mask"].shape
    size = (image_size, image_size)
    image = cv2.resize(example["image"], size, interpolation=cv2.INTER_CUBIC)
    mask = cv2.resize(example["mask"].astype(np.uint8), size, interpolation=cv2.INTER_NEAREST)
    return {
        "image": image,
        "mask": mask.astype(bool),
        "orig_size": np.array([height, width], np.int32),
        "index": np.int32(example["index"]),
    }


def pad_batch(examples: Sequence[Example], batch_size: int) -> Example:
    """Stacks ``examples`` and pads them to ``batch_size`` rows; ``valid`` is False on padding.

    Padding rows are zeros with ``index`` -1.
    """
    batch = {key: np.stack([ex[key] for ex in examples]) for key in examples[0]}
    missing = batch_size - len(examples)
    if missing:
        for key, value in batch.items():
            fill = -1 if key == "index" else 0
            padding = np.full((missing, *value.shape[1:]), fill, value.dtype)
            batch[key] = np.concatenate([value, padding])
    batch["valid"] = np.arange(batch_size) < len(examples)
    return batch


def make_dataset(
    subset: Subset, cfg: DataConfig, shard_index: int = 0, shard_count: int = 1
) -> grain.IterDataset:
    """Batches of ``subset`` per ``cfg``, for process ``shard_index`` of ``shard_count``.

    Each batch holds ``image`` (B, S, S, 3) uint8, ``mask`` (B, S, S) bool, ``orig_size`` (B, 2)
    int32 (H, W before resizing), ``index`` (B,) int32 into ``subset.samples`` and ``valid``
    (B,) bool, with S = ``cfg.image_size`` and B = ``cfg.batch_size``. Shard ``k`` holds samples
    ``k, k + shard_count, ...``; shuffling permutes within the shard, differently each epoch.
    Iterate with ``iter(ds)``; the iterator's ``get_state()``/``set_state()`` checkpoint it.
    ``cfg.worker_count`` > 0 reads in that many processes (same batches, same order); their
    skips are logged there but not added to ``subset.skips`` of this process.
    """
    _check_args(subset, cfg, shard_index, shard_count)
    ds = grain.MapDataset.source(SubsetSource(subset))[shard_index::shard_count]
    if cfg.shuffle:
        ds = ds.shuffle(seed=cfg.seed)
    ds = ds.repeat(cfg.num_epochs).map(lambda example: resize_example(example, cfg.image_size))
    read = grain.ReadOptions(num_threads=READ_THREADS, prefetch_buffer_size=PREFETCH_BUFFER)
    it = ds.to_iter_dataset(read)  # drops the None of broken samples
    if cfg.worker_count > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.worker_count))
    return it.batch(
        cfg.batch_size,
        drop_remainder=cfg.drop_remainder,
        batch_fn=lambda examples: pad_batch(examples, cfg.batch_size),
    )


def _check_args(subset: Subset, cfg: DataConfig, shard_index: int, shard_count: int) -> None:
    if len(subset) == 0:
        raise DataError(f"{subset.name}: no usable samples under {subset.root} ({subset.skips.summary()})")
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"shard_index {shard_index} is not in [0, {shard_count})")
    for name in ("image_size", "batch_size", "num_epochs"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"data.{name} must be at least 1, got {getattr(cfg, name)}")
    if cfg.worker_count < 0:
        raise ValueError(f"data.worker_count must be 0 or more, got {cfg.worker_count}")
