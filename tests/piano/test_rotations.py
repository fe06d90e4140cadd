"""Rotation helpers (piano.rotations) that the layer's exported graphs do not already exercise."""

from __future__ import annotations

import numpy as np

from piano.rotations import axis_angle_left_jacobian, axis_angle_to_matrix, matrix_to_axis_angle


def test_left_jacobian_turns_a_small_change_of_the_axis_angle() -> None:
    """exp(aa + d) = exp(J(aa) d) exp(aa) to first order, for large, small and zero angles."""
    rng = np.random.default_rng(0)
    aa = np.concatenate([rng.normal(0, 1.2, (50, 3)), rng.normal(0, 1e-5, (5, 3)), np.zeros((1, 3))])
    d = rng.normal(0, 1e-6, aa.shape)
    turned = axis_angle_to_matrix(aa + d) @ np.swapaxes(axis_angle_to_matrix(aa), -1, -2)
    want = matrix_to_axis_angle(turned)
    got = np.einsum("nij,nj->ni", axis_angle_left_jacobian(aa), d)
    np.testing.assert_allclose(got, want, atol=1e-11)
    assert np.abs(got).max() > 1e-7  # the change itself, not only its error, is measured
