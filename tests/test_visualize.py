import numpy as np
from PIL import Image

from defcorn_env.visualize import contact_sheet, instance_colour, overlay_masks


def test_overlay_changes_only_masked_pixels():
    image = np.full((8, 8, 3), 100, np.uint8)
    mask = np.zeros((8, 8), np.int32)
    mask[2:4, 2:4] = 1
    mask[5, 5] = 3
    out = overlay_masks(image, mask)
    assert np.array_equal(out[mask == 0], image[mask == 0])
    assert not np.array_equal(out[mask == 1], image[mask == 1])
    assert not np.array_equal(out[2, 2], out[5, 5])
    assert not np.array_equal(instance_colour(1), instance_colour(2))


def test_contact_sheet_writes_a_png(tmp_path):
    rng = np.random.default_rng(0)
    rows = [
        {"images": rng.integers(0, 255, (3, 16, 16, 3), dtype=np.uint8), "masks": np.ones((3, 16, 16), np.int32), "title": "Fetch the can.", "labels": ["can"]},
        {"images": rng.integers(0, 255, (2, 16, 16, 3), dtype=np.uint8), "masks": np.zeros((2, 16, 16), np.int32), "title": "Give me the mug."},
    ]
    path = contact_sheet(rows, tmp_path / "sheet.png")
    with Image.open(path) as im:
        assert im.width > 200 and im.height > 200
