"""Class counts and the sample grid: size, letterboxing, and overlay confined to the mask."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from affgrasp_jax.data.inspect import CAPTION_HEIGHT, class_histogram, render_grid
from affgrasp_jax.data.sample import AffordanceSample, LoadedSample

GREY = 100  # image value that differs from every drawing colour in every channel


def sample(sample_id, object_class="mug", question=None):
    return AffordanceSample(
        sample_id=sample_id,
        subset="unit",
        image_path=Path(f"{sample_id}.jpg"),
        mask_path=Path(f"{sample_id}.png"),
        object_class=object_class,
        question=question,
    )


def loaded(sample_id, mask, question="Which part would you hold to pour tea from it?"):
    image = np.full((*mask.shape, 3), GREY, np.uint8)
    return LoadedSample(sample=sample(sample_id, question=question), image=image, mask=mask)


def read_rgb(path):
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_class_histogram_orders_by_count_then_name():
    classes = ["pan", "mug", "knife", "mug", "pan", "cup"]
    samples = [sample(str(i), c) for i, c in enumerate(classes)]
    histogram = class_histogram(samples)
    assert list(histogram.items()) == [("mug", 2), ("pan", 2), ("cup", 1), ("knife", 1)]
    assert class_histogram([]) == {}


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """A 2-column sheet of three 64-pixel cells: a square image, a wide image, an empty mask."""
    square_mask = np.zeros((64, 64), bool)
    square_mask[10:40, 20:50] = True  # a rectangle, so its prompt box lies on the mask's edge
    wide_mask = np.zeros((32, 64), bool)
    wide_mask[8:24, 8:56] = True
    items = [
        loaded("square", square_mask),
        loaded("wide", wide_mask),
        loaded("none", np.zeros((64, 64), bool), question=None),
    ]
    path = render_grid(items, tmp_path_factory.mktemp("grid") / "sub" / "grid.png", cols=2, cell=64)
    return path, square_mask, wide_mask


def test_grid_png_has_the_expected_size(grid):
    path, *_ = grid
    assert path.exists() and path.suffix == ".png"
    assert read_rgb(path).shape == (2 * (64 + CAPTION_HEIGHT), 2 * 64, 3)


def test_overlay_changes_exactly_the_mask_pixels(grid):
    path, square_mask, _ = grid
    cell = read_rgb(path)[:64, :64]  # the image part of the first cell, above its caption
    changed = (cell != GREY).any(axis=-1)
    np.testing.assert_array_equal(changed, square_mask)
    # Tinted interior: towards red. The box outline runs along the mask's edge (green), the
    # point sits at the inscribed centre x = 34, y = 24 (blue), nowhere else.
    red, green, blue = cell[12, 22].astype(int)
    assert red > GREY and green < GREY and blue < GREY
    for y, x in [(10, 30), (39, 30), (20, 20), (20, 49)]:
        assert cell[y, x].argmax() == 1
    assert cell[24, 34].argmax() == 2 and cell[12, 22].argmax() == 0


def test_wide_image_is_letterboxed_in_the_centre(grid):
    path, _, wide_mask = grid
    cell = read_rgb(path)[:64, 64:128]
    # 64 x 32 fits the 64-pixel square at scale 1, 16 rows down; bars above and below.
    background = cell[0, 0].copy()
    assert (background != GREY).all()
    assert (cell[:16] == background).all() and (cell[48:] == background).all()
    np.testing.assert_array_equal((cell[16:48] != GREY).any(axis=-1), wide_mask)


def test_captions_are_drawn_below_each_image(grid):
    path, *_ = grid
    sheet = read_rgb(path)
    first_caption = sheet[64 : 64 + CAPTION_HEIGHT, :64]
    assert (first_caption != first_caption[0, 0]).any()  # some text pixels
    empty_slot = sheet[64 + CAPTION_HEIGHT :, 64:]  # the fourth slot of the 2 x 2 grid
    assert (empty_slot == empty_slot[0, 0]).all()


def test_render_grid_rejects_bad_input(tmp_path):
    good = loaded("a", np.ones((8, 8), bool))
    with pytest.raises(ValueError, match="at least one"):
        render_grid([], tmp_path / "g.png")
    with pytest.raises(ValueError, match=".png"):
        render_grid([good], tmp_path / "g.jpg")
    bad = LoadedSample(sample=good.sample, image=good.image, mask=np.ones((4, 8), bool))
    with pytest.raises(ValueError, match="differ"):
        render_grid([bad], tmp_path / "g.png")
