"""Pose planner (Sec. IV-D): orientation from n_v and the surface normal, Eq. 8 centring, marching."""

import numpy as np
import pytest

from usseg.eval.planner import PlannerParams, PosePlanner, rotation_toward, surface_normal_from_points
from usseg.geometry import ImageGeometry, make_transform, probe_rotation


def _start():
    return make_transform(probe_rotation([0, 1, 0], [0, 0, -1]), (600.0, 0.0, 100.0))


def test_orientation_y_along_vessel_z_along_normal():
    pl = PosePlanner(PlannerParams(), [0, 0, 1], _start())
    d = np.array([0.3, 1.0, 0.2])  # vessel dips: Y is its projection onto the surface
    R = pl.desired_rotation(d)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)
    yh = np.array([0.3, 1.0, 0.0]) / np.linalg.norm([0.3, 1.0, 0.0])
    np.testing.assert_allclose(R[:, 1], yh, atol=1e-12)
    np.testing.assert_allclose(R[:, 0], np.cross(R[:, 1], R[:, 2]), atol=1e-12)
    # a centreline has no sign: the marching direction stays continuous
    np.testing.assert_allclose(pl.desired_rotation(-d), R, atol=1e-12)


def test_centring_step_moves_along_x_by_the_image_offset():
    geom = ImageGeometry()
    T0 = _start()
    T_fp = make_transform(np.eye(3), (0, 0, 150.0))
    T_bf = T0 @ np.linalg.inv(T_fp)
    pl = PosePlanner(PlannerParams(centring_gain=1.0, integral_pos_per_s=0.0, integral_rot_per_s=0.0), [0, 0, 1], T0)
    u = (geom.width_px - 1) / 2 + 20  # vessel 20 px right of the centre line
    pl.observe_centroid((u, 100.0), T_bf, T_fp, geom)
    T = pl.target(T0, 0.01)
    step = T[:3, 3] - T0[:3, 3]
    assert np.dot(step, T0[:3, 0]) == pytest.approx(20 * geom.spacing_x_mm, abs=1e-9)
    assert abs(np.dot(step, T0[:3, 1])) < 1e-9 and abs(np.dot(step, T0[:3, 2])) < 1e-9
    # a far blob (a wrong one) cannot yank the probe by more than max_centring_step_mm
    pl.observe_centroid((geom.width_px - 1.0, 100.0), T_bf, T_fp, geom)
    assert np.dot(pl.target(T0, 0.01)[:3, 3] - T0[:3, 3], T0[:3, 0]) == pytest.approx(5.0)


def test_predicted_lateral_integral_ignores_the_move_made_since_the_image():
    """A delayed image shows the vessel 1 mm right; the probe has moved 1 mm right since: with
    integral_pos_predict the image-driven integral sees no offset left, without it winds up."""
    geom = ImageGeometry()
    T0 = _start()
    T_fp = make_transform(np.eye(3), (0, 0, 150.0))
    T_bf_acq = T0 @ np.linalg.inv(T_fp)
    T_now = T0.copy()
    T_now[:3, 3] += 1.0 * T0[:3, 0]
    u = (geom.width_px - 1) / 2 + 1.0 / geom.spacing_x_mm
    for predict, grows in ((True, False), (False, True)):
        pl = PosePlanner(PlannerParams(integral_pos_predict=predict), [0, 0, 1], T0)
        for _ in range(10):
            pl.observe_centroid((u, 100.0), T_bf_acq, T_fp, geom, dt_s=0.1, T_meas=T_now)
        assert (abs(pl.x_int) > 0.5) is grows and (abs(pl.x_int) < 1e-9) is not grows


def test_marching_starts_only_when_told_and_runs_at_speed():
    T0 = _start()
    pl = PosePlanner(PlannerParams(speed_mm_s=10.0), [0, 0, 1], T0)
    assert np.allclose(pl.target(T0, 0.01)[:3, 3], T0[:3, 3])
    pl.start_moving(T0)
    T = T0.copy()
    for _ in range(50):  # the probe follows perfectly: 0.5 s at 10 mm/s
        T = pl.target(T, 0.01)
    assert np.dot(T[:3, 3] - T0[:3, 3], T0[:3, 1]) == pytest.approx(5.0, rel=1e-6)


def test_turn_rate_is_limited():
    R0 = probe_rotation([0, 1, 0], [0, 0, -1])
    R1 = probe_rotation([1, 1, 0], [0, 0, -1])
    R = rotation_toward(R0, R1, np.radians(10))
    ang = np.degrees(np.arccos((np.trace(R0.T @ R) - 1) / 2))
    assert ang == pytest.approx(10.0, abs=1e-6)
    np.testing.assert_allclose(rotation_toward(R0, R1, np.radians(90)), R1)


def test_surface_normal_from_contact_points():
    n_true = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    e1 = np.cross(n_true, [1, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_true, e1)
    pts = np.array([[0, 0, 0], 20 * e1, 15 * e2, 10 * e1 - 5 * e2]) + [600, 0, 100]
    np.testing.assert_allclose(surface_normal_from_points(pts), n_true, atol=1e-9)
    with pytest.raises(ValueError, match="collinear"):
        surface_normal_from_points([[0, 0, 0], [1, 0, 0], [2, 0, 0]])
