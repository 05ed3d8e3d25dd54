import numpy as np

from gril_train.diagnose import _r2, yellow_centroid_x


def test_yellow_centroid_finds_the_truck_colour_and_ignores_the_rest():
    f = np.zeros((3, 8, 10, 3), dtype=np.uint8)
    f[..., 1] = 120  # green forest
    f[0, 2:4, 6:8] = (230, 200, 30)  # yellow block at columns 6-7
    f[1, 0, 0] = (230, 200, 30)  # one pixel: below min_px
    cx = yellow_centroid_x(f, min_px=3)
    assert abs(cx[0] - 0.7) < 1e-9  # centres 6.5 and 7.5 of 10 -> mean 0.7
    assert np.isnan(cx[1]) and np.isnan(cx[2])


def test_r2_of_a_linear_relation_and_of_noise():
    x = np.linspace(-1, 1, 50)
    assert abs(_r2(x, 3 * x + 1) - 1.0) < 1e-12
    rng = np.random.default_rng(0)
    assert _r2(x, rng.normal(size=50)) < 0.2
    assert np.isnan(_r2(x, np.zeros(50)))
