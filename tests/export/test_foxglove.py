"""The /tf quaternion by its laws: it rebuilds the rotation it came from, for every angle."""

import numpy as np
import pytest

from export.foxglove import quaternion


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: the 3x3 rotation by ``angle`` about the unit ``axis``."""
    x, y, z = axis / np.linalg.norm(axis)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def matrix(q: tuple[float, float, float, float]) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.3, np.pi / 2, np.pi - 1e-9, np.pi])
def test_the_quaternion_rebuilds_its_rotation(angle):
    rng = np.random.default_rng(0)
    for axis in [*np.eye(3), *rng.normal(size=(20, 3))]:
        r = rotation(axis, angle)
        q = quaternion(r)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(matrix(q), r, atol=1e-9)


def test_identity_is_x_y_z_w_zero_zero_zero_one_and_a_bad_shape_is_refused():
    assert quaternion(np.eye(3)) == pytest.approx((0.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="3x3"):
        quaternion(np.eye(4))
