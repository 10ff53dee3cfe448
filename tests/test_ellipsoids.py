"""Map sanitation: nothing degenerate reaches the distance math, and every repair is counted."""

import numpy as np
import pytest

from filter import EllipsoidSet
from filter.ellipsoids import MIN_SEMI_AXIS_M


def _good(n):
    return np.zeros((n, 3)) + np.arange(n)[:, None], np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), 0.1)


def test_bad_entries_are_dropped_and_counted():
    means, quats, scales = _good(8)
    means[0, 1] = np.nan
    scales[1, 2] = np.inf
    scales[2, 0] = 0.0
    scales[3, 1] = -0.2
    quats[4] = 0.0
    quats[5] = [2.0, 0, 0, 0]  # not unit: repaired
    scales[6, 2] = 1e-12  # too thin: raised
    op = np.full(8, 0.5)
    op[7] = 1.7  # clipped
    e = EllipsoidSet(means, quats, scales, op)
    assert len(e) == 3
    r = e.report
    assert (r.n_dropped_nonfinite, r.n_dropped_bad_scale, r.n_dropped_zero_quat) == (2, 2, 1)
    assert r.n_raised_thin_axis == 1 and r.n_clipped_opacity == 1 and e.n_dropped == 5
    np.testing.assert_allclose(np.linalg.norm(e.quats, axis=1), 1.0)
    assert e.scales.min() == MIN_SEMI_AXIS_M
    assert e.opacities.max() == 1.0
    np.testing.assert_array_equal(e.means[:, 0], [5.0, 6.0, 7.0])


def test_kept_rows_are_the_good_ones_in_order():
    means, quats, scales = _good(5)
    scales[1, 0] = np.nan
    scales[3, 0] = 0.0
    e = EllipsoidSet(means, quats, scales)
    np.testing.assert_array_equal(e.means[:, 0], [0.0, 2.0, 4.0])


@pytest.mark.parametrize("with_principal", [False, True])
def test_repairs_never_touch_the_callers_arrays(with_principal):
    """The set repairs its own copies: quaternions normalised, thin axes raised, opacities clipped."""
    means, quats, scales = _good(4)
    quats[0] = [2.0, 0, 0, 0]
    scales[1] = [0.1, 0.1, 1e-12]
    op = np.array([0.5, 1.7, -0.2, 0.9])
    rot = np.tile(np.eye(3), (4, 1, 1))
    axes = scales.copy()
    given = [a.copy() for a in (means, quats, scales, op, rot, axes)]
    e = EllipsoidSet(means, quats, scales, op, principal=(rot, axes) if with_principal else None)
    for before, after in zip(given, (means, quats, scales, op, rot, axes)):
        np.testing.assert_array_equal(before, after)
    assert e.quats[0, 0] == 1.0 and e.scales.min() == MIN_SEMI_AXIS_M and e.opacities.min() == 0.0
    if with_principal:
        assert e.principal_frames()[1].min() == MIN_SEMI_AXIS_M


def test_map_arrays_are_read_only():
    e = EllipsoidSet(*_good(3))
    with pytest.raises(ValueError):
        e.means[0, 0] = 1.0


@pytest.mark.parametrize(
    "means, quats, scales",
    [
        (np.zeros((3, 2)), np.zeros((3, 4)), np.ones((3, 3))),
        (np.zeros((3, 3)), np.zeros((2, 4)), np.ones((3, 3))),
        (np.zeros((3, 3)), np.zeros((3, 4)), np.ones(3)),
    ],
)
def test_wrong_shapes_raise_a_clear_error(means, quats, scales):
    with pytest.raises(ValueError, match="shape|length"):
        EllipsoidSet(means, quats, scales)


def test_empty_map_is_valid():
    assert len(EllipsoidSet.empty()) == 0


def test_given_principal_frames_give_the_filter_the_same_map_as_computed_ones():
    from filter import SafetyFilter
    from filter.ellipsoids import quat_to_matrix, sort_axes_descending

    rng = np.random.default_rng(7)
    k = 300
    means = rng.uniform(-2, 2, (k, 3))
    quats = rng.normal(size=(k, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    scales = rng.uniform(0.01, 0.3, (k, 3))
    rot, axes = sort_axes_descending(quat_to_matrix(quats), scales)
    plain = SafetyFilter(EllipsoidSet(means, quats, scales))
    given = SafetyFilter(EllipsoidSet(means, quats, scales, principal=(rot, axes)))
    for _ in range(20):
        p, v, u = rng.uniform(-2, 2, 3), rng.normal(size=3), rng.normal(size=3) * 3
        a, b = plain.filter(p, v, u), given.filter(p, v, u)
        # The set computes its frames from the normalised quaternions: the same frames to rounding, and
        # inside the barrier (the push-out) that rounding reaches the command.
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12)
        assert a.status == b.status


def test_principal_frames_that_are_non_finite_or_not_descending_drop_their_rows():
    from filter.ellipsoids import quat_to_matrix, sort_axes_descending

    k = 4
    quats = np.tile([1.0, 0, 0, 0], (k, 1))
    scales = np.tile([0.3, 0.2, 0.1], (k, 1))
    rot, axes = sort_axes_descending(quat_to_matrix(quats), scales)
    rot[1, 0, 0] = np.nan
    axes[2] = [0.1, 0.2, 0.3]
    e = EllipsoidSet(np.zeros((k, 3)), quats, scales, principal=(rot, axes))
    assert len(e) == 2 and e.report.n_dropped_bad_frame == 2 and e.n_dropped == 2
    r, a = e.principal_frames()
    assert r.shape == (2, 3, 3) and np.all(a[:, 0] >= a[:, 1])
