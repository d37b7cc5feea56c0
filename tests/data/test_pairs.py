"""Image augmentation keeps pixels and camera geometry consistent; depth targets land in the right cells."""
import numpy as np
import pytest

from pipelines.core.config import DataConfig
from pipelines.data.augment import ImageAug, image_aug_matrix, sample_image_aug, warp_image
from pipelines.data.pairs import depth_target_map


@pytest.mark.parametrize("aug", [
    ImageAug(0.5, 10.0, 20.0, False, 0.0),
    ImageAug(0.45, 3.0, 7.0, True, 0.0),
    ImageAug(0.55, 12.0, 15.0, True, 5.0),
])
def test_warp_moves_a_pixel_where_the_matrix_says(aug):
    img = np.zeros((180, 320, 3), dtype=np.uint8)
    u0, v0 = 201, 117
    img[v0 - 2:v0 + 3, u0 - 2:u0 + 3] = 255  # a 5x5 blob, robust to resampling
    out_hw = (64, 128)
    ida = image_aug_matrix(aug, out_hw)
    out = warp_image(img, ida, out_hw)[..., 0].astype(np.float64)
    vs, us = np.mgrid[:out_hw[0], :out_hw[1]]
    centre = np.array([(us * out).sum(), (vs * out).sum()]) / out.sum()
    np.testing.assert_allclose(centre, (ida @ [u0, v0, 1.0])[:2], atol=0.3)


def test_test_time_aug_is_deterministic_and_fills_the_input():
    cfg = DataConfig(image_size=(128, 320))
    a = sample_image_aug((900, 1600), cfg, False, np.random.default_rng(0))
    b = sample_image_aug((900, 1600), cfg, False, np.random.default_rng(1))
    assert a == b and a.scale == 0.2 and not a.flip and a.rotate_deg == 0.0
    # The bottom of the resized image is kept (crop_bottom = 0): 900 * 0.2 - 128 rows cut from the top.
    assert a.y0 == pytest.approx(180 - 128)


def test_the_references_test_resize_adds_to_the_scale_at_test_time_only():
    """The reference's resize_test 0.04 at 256 x 704: test images at 0.48 of 1600 x 900, cropped at (32, 176)."""
    cfg = DataConfig(image_size=(256, 704), resize_jitter=(0.0, 0.0), flip=False, rotate_deg=0.0, test_resize=0.04)
    test = sample_image_aug((900, 1600), cfg, False, np.random.default_rng(0))
    assert (test.scale, test.x0, test.y0) == pytest.approx((0.48, 32.0, 176.0))
    train = sample_image_aug((900, 1600), cfg, True, np.random.default_rng(0))
    assert (train.scale, train.x0, train.y0) == pytest.approx((0.44, 0.0, 140.0))   # training: unchanged


def test_depth_targets_take_the_nearest_point_per_cell():
    ida = np.eye(3)
    uvd = np.array([[3.0, 2.0, 10.0], [5.0, 6.0, 7.0], [17.0, 1.0, 30.0], [-1.0, 0.0, 5.0], [16.4, 0.2, 20.0]])
    d = depth_target_map(uvd, ida, (16, 32), stride=8)
    assert d.shape == (2, 4)
    assert d[0, 0] == 7.0  # two points in cell (0, 0): nearest kept
    assert d[0, 2] == 20.0  # 16.4 and 17.0 share cell 2; 20 m is nearer than 30 m
    assert (d > 0).sum() == 2  # the point at u = -1 is outside
