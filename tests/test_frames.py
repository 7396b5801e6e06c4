"""flightstack.link.frames: ENU/FLU <-> NED/FRD, checked both ways against rotation matrices and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from flightstack.link import frames as fr

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
quat = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1).map(
    lambda q: np.array(q) / np.linalg.norm(q)
)


def _rot(q_wxyz):
    return Rotation.from_quat(np.roll(np.asarray(q_wxyz), -1)).as_matrix()


def test_known_vectors():
    np.testing.assert_array_equal(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])  # east 1, north 2, up 3
    np.testing.assert_array_equal(fr.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_array_equal(fr.frd_to_flu([1.0, -2.0, -3.0]), [1.0, 2.0, 3.0])
    batch = np.arange(24.0).reshape(2, 4, 3)
    assert fr.enu_to_ned(batch).shape == (2, 4, 3)
    np.testing.assert_array_equal(fr.ned_to_enu(fr.enu_to_ned(batch)), batch)


def test_known_attitudes():
    # level, nose east: ENU yaw 0 = NED yaw +90 deg
    q_ned = fr.quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(fr.yaw_from_quat(q_ned), math.pi / 2, atol=1e-12)
    np.testing.assert_allclose(fr.euler_zyx_from_quat(q_ned)[:2], 0.0, atol=1e-12)
    # level, nose north: NED identity
    q_enu_north = fr.quat_from_euler_zyx(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(fr.quat_enu_flu_to_ned_frd(q_enu_north), [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(fr.quat_ned_frd_to_enu_flu([1, 0, 0, 0]), q_enu_north, atol=1e-12)
    # roll right 10 deg in FRD (right wing down) = roll +10 deg about the forward axis in FLU too
    q = fr.quat_ned_frd_to_enu_flu(fr.quat_from_euler_zyx(math.radians(10), 0.0, 0.0))
    rpy = fr.euler_zyx_from_quat(q)
    np.testing.assert_allclose(rpy, [math.radians(10), 0.0, math.pi / 2], atol=1e-12)
    # nose up in FRD (pitch +) is nose up in FLU: ENU/FLU pitch is about the left axis -> negative
    q = fr.quat_ned_frd_to_enu_flu(fr.quat_from_euler_zyx(0.0, math.radians(15), 0.0))
    R = fr.quat_to_rotation_matrix(q)
    assert R[2, 0] > 0.2  # body forward axis points up in ENU


@settings(max_examples=60, deadline=None)
@given(vec3)
def test_vector_round_trips(v):
    np.testing.assert_array_equal(fr.ned_to_enu(fr.enu_to_ned(v)), v)
    np.testing.assert_array_equal(fr.enu_to_ned(fr.ned_to_enu(v)), v)
    np.testing.assert_array_equal(fr.frd_to_flu(fr.flu_to_frd(v)), v)
    np.testing.assert_allclose(fr.enu_to_ned(v), fr.R_NED_ENU @ v)
    np.testing.assert_allclose(fr.flu_to_frd(v), fr.R_FLU_FRD @ v)


@settings(max_examples=60, deadline=None)
@given(quat, vec3)
def test_quaternion_conversion_matches_matrices(q, v_flu):
    q_ned = fr.quat_enu_flu_to_ned_frd(q)
    # R_ned_frd = R_NED_ENU @ R_enu_flu @ R_FLU_FRD (FRD and FLU share the x axis)
    np.testing.assert_allclose(_rot(q_ned), fr.R_NED_ENU @ _rot(q) @ fr.R_FLU_FRD, atol=1e-9)
    # a body vector mapped to the world gives the same physical vector either way
    w_enu = _rot(q) @ v_flu
    w_ned = _rot(q_ned) @ fr.flu_to_frd(v_flu)
    np.testing.assert_allclose(fr.ned_to_enu(w_ned), w_enu, atol=1e-6 * (1 + np.abs(v_flu).max()))
    # round trips (up to the q / -q sign; w >= 0 canonical)
    back = fr.quat_ned_frd_to_enu_flu(q_ned)
    np.testing.assert_allclose(np.abs(np.dot(back, q)), 1.0, atol=1e-9)
    assert back[0] >= 0.0 and q_ned[0] >= 0.0
    np.testing.assert_allclose(fr.quat_to_rotation_matrix(q), _rot(q), atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(angle, st.floats(-1.2, 1.2), st.floats(-1.2, 1.2))
def test_yaw_conversion_agrees_with_quaternions(yaw_enu, roll, pitch):
    q_enu = fr.quat_from_euler_zyx(roll, pitch, yaw_enu)
    np.testing.assert_allclose(_rot(q_enu), Rotation.from_euler("ZYX", [yaw_enu, pitch, roll]).as_matrix(),
                               atol=1e-12)
    yaw_ned = fr.yaw_enu_to_ned(yaw_enu)
    q_ned = fr.quat_enu_flu_to_ned_frd(q_enu)
    # heading of the forward axis projected on the horizontal plane
    fwd_ned = _rot(q_ned)[:, 0]
    if math.hypot(fwd_ned[0], fwd_ned[1]) > 1e-3:
        assert abs(fr.wrap_pi(math.atan2(fwd_ned[1], fwd_ned[0]) - yaw_ned)) < 1e-9
    assert abs(fr.wrap_pi(fr.yaw_ned_to_enu(yaw_ned) - yaw_enu)) < 1e-12
    # roll / pitch are the same angles in both conventions (FRD pitch up = FLU pitch up)
    rpy_ned = fr.euler_zyx_from_quat(q_ned)
    np.testing.assert_allclose(rpy_ned[:2], [roll, -pitch], atol=1e-9)


def test_yaw_helpers():
    assert fr.yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)
    assert fr.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    assert fr.yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)
    assert math.isnan(fr.yaw_enu_to_ned(math.nan))
    assert fr.yaw_rate_enu_to_ned(0.3) == -0.3
    np.testing.assert_allclose(fr.wrap_pi(np.array([3 * math.pi, -3 * math.pi + 0.1])), [math.pi, -math.pi + 0.1])


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="v_enu"):
        fr.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="q_enu_flu_wxyz"):
        fr.quat_enu_flu_to_ned_frd([1.0, 0.0, 0.0])
