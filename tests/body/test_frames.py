import numpy as np
import pytest

from refu.body.frames import BOX_MARGIN, TARGET_HEIGHT, Normalisation, R_world_anny, anny_to_world_axes, fit_normalisation


def test_anny_axes_map_to_ours():
    # Anny: Z up, faces -Y, +X its left. Ours: Y up, faces +Z, +X its left.
    up, front, left = anny_to_world_axes(np.array([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]]))
    assert np.allclose(up, [0, 1, 0]) and np.allclose(front, [0, 0, 1]) and np.allclose(left, [1, 0, 0])
    assert np.isclose(np.linalg.det(R_world_anny), 1.0)


def test_normalisation_height_centre_and_round_trip():
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, 0.0, -0.2], [0.3, 1.7, 0.2], size=(500, 3)) + [5.0, 2.0, -1.0]
    n = fit_normalisation(pts)
    w = n.apply(pts)
    assert np.isclose(np.ptp(w[:, 1]), TARGET_HEIGHT)
    assert np.allclose(0.5 * (w.min(0) + w.max(0)), 0.0, atol=1e-9)
    assert np.allclose(n.invert(w), pts)
    assert np.isclose(n.cm_per_unit, 100.0 * np.ptp(pts[:, 1]) / TARGET_HEIGHT)
    assert Normalisation.from_dict(n.to_dict()) == n


def test_wide_subject_is_shrunk_into_the_box():
    pts = np.array([[-1.2, 0.0, 0.0], [1.2, 1.0, 0.1]])  # arms spread wider than tall
    w = fit_normalisation(pts).apply(pts)
    assert np.abs(w).max() <= 1.0 - BOX_MARGIN + 1e-9


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.array([[0, 0, 0], [1, 0, 0.0]]), np.array([[np.nan, 0, 0]])])
def test_bad_points_are_refused(bad):
    with pytest.raises(ValueError):
        fit_normalisation(bad)
