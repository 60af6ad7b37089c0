"""Target probe pose from the centreline estimate (Sec. IV-D).

Orientation: Y_p along the estimated centreline n_v, Z_p along the contact
surface normal (into the tissue), X_p = Y_p x Z_p. Position: the centring step
Delta P of Eq. 8 moves the probe along X_p so the vessel's horizontal centre
lands on the image centre line, and a marching set-point advances at 1 cm/s
along the (surface-projected) centreline once the ring buffer is full.

Why the marching set-point is integrated and not re-derived from the measured
pose each tick: an impedance-controlled arm lags its set-point by D v / K
(about 1 mm at 1 cm/s); a target of "measured + v dt" would ask for a spring
force far below the damping force and the probe would crawl. The lateral (X_p)
and normal (Z_p) components are taken relative to the measured pose, so the
force along Z_p stays F_d and centring does not wind up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from usseg.geometry import (
    ImageGeometry,
    invert_transform,
    make_transform,
    normalize,
    pixels_to_base_mm,
    probe_rotation,
    so3_exp,
    so3_log,
)


@dataclass(frozen=True)
class PlannerParams:
    speed_mm_s: float = 10.0  # marching speed along n_v (paper: 1 cm/s)
    centring_gain: float = 0.5  # fraction of Eq. 8's Delta P applied per control period (1 = the paper)
    max_turn_rate_deg_s: float = 90.0  # rate limit of the commanded orientation
    max_lead_mm: float = 4.0  # how far the marching set-point may run ahead of the probe
    max_centring_step_mm: float = 5.0  # clip of one Delta P (a wrong blob cannot yank the probe)
    # Outer-loop integral action on the *measured* pose. A compliant arm settles away from
    # its set-point by (friction + tissue drag) / K; with K_A = 2 Nm/rad about the probe
    # axis that is degrees. The integrators shift the set-point until the measured pose
    # matches the goal (0 disables them: the paper's plain set-point streaming).
    integral_rot_per_s: float = 3.0
    integral_rot_max_deg: float = 10.0
    integral_rot_band_deg: float = 3.0  # integrate only near the goal (no wind-up while turning)
    integral_pos_per_s: float = 6.0  # safe with integral_pos_predict only (README, closed loop)
    integral_pos_max_mm: float = 3.0
    # "tick": integrate the lateral error to the current pose every control period (the
    # original); "image": integrate the offset each image shows, once per image, so a
    # delayed image is not integrated again at every control tick (no hunting under latency)
    integral_pos_source: str = "image"
    # "image" integral: subtract the probe's own lateral motion between the image's acquisition
    # and its arrival (measured poses), so the integrator sees the offset as it is now and not as
    # it was one latency ago (a Smith predictor on the lateral loop; without it gain 6 oscillates
    # at 150 ms of image latency and gain 3 at 300 ms)
    integral_pos_predict: bool = True


def surface_normal_from_points(points_mm: np.ndarray) -> np.ndarray:
    """Unit normal of the plane through >= 3 contact points (SVD), pointing up (+z base)."""
    P = np.asarray(points_mm, float).reshape(-1, 3)
    if len(P) < 3:
        raise ValueError("need at least three contact points for a surface normal")
    Q = P - P.mean(axis=0)
    _, s, vt = np.linalg.svd(Q, full_matrices=False)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        raise ValueError("contact points are collinear: cannot estimate a surface normal")
    n = vt[-1]
    return n if n[2] >= 0 else -n


def rotation_toward(R_from: np.ndarray, R_to: np.ndarray, max_angle_rad: float) -> np.ndarray:
    """Rotate R_from towards R_to by at most ``max_angle_rad`` (geodesic)."""
    R_rel = R_from.T @ R_to
    c = min(1.0, max(-1.0, 0.5 * (np.trace(R_rel) - 1.0)))
    th = float(np.arccos(c))
    if th <= max_angle_rad or th < 1e-9:
        return R_to.copy()
    v = np.array([R_rel[2, 1] - R_rel[1, 2], R_rel[0, 2] - R_rel[2, 0], R_rel[1, 0] - R_rel[0, 1]])
    nv = np.linalg.norm(v)
    if nv < 1e-9:  # 180 deg: any axis orthogonal works; use the symmetric part
        M = 0.5 * (R_rel + np.eye(3))
        k = int(np.argmax(np.diag(M)))
        axis = M[:, k] / np.linalg.norm(M[:, k])
    else:
        axis = v / nv
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = max_angle_rad
    return R_from @ (np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K))


class PosePlanner:
    """Turns fits and image observations into streamed probe set-points."""

    def __init__(self, params: PlannerParams, surface_normal_base: ArrayLike, T_start_mm: np.ndarray) -> None:
        self.params = params
        self.n_s = normalize(surface_normal_base)  # outward (out of the tissue)
        T0 = np.asarray(T_start_mm, float)
        self.y_axis = normalize(T0[:3, 1])  # marching direction (sign kept continuous)
        self.R_cmd = T0[:3, :3].copy()
        self.march_point = T0[:3, 3].copy()
        self.centre_point = None  # base-frame point the probe centre should sit over (Eq. 8)
        self.moving = False
        self.w_int = np.zeros(3)  # rotation-vector integral, probe frame (rad)
        self.x_int = 0.0  # lateral integral along X_p (mm)

    def desired_rotation(self, direction: ArrayLike) -> np.ndarray:
        """Y_p along n_v (sign continuous with the current marching direction), Z_p = -n_s."""
        z = -self.n_s
        d = np.asarray(direction, float)
        d = d - np.dot(d, z) * z
        if np.linalg.norm(d) < 1e-6:  # centreline along the normal: keep the heading
            d = self.y_axis
        d = normalize(d)
        if np.dot(d, self.y_axis) < 0:
            d = -d
        return probe_rotation(d, z)

    def observe_fit(self, direction: ArrayLike | None) -> None:
        """A new centreline estimate: new orientation goal."""
        if direction is None or not np.all(np.isfinite(direction)):
            return
        self._R_goal = self.desired_rotation(direction)

    def observe_centroid(
        self,
        centroid_uv: tuple[float, float] | None,
        T_base_flange_acq: np.ndarray,
        T_flange_probe: np.ndarray,
        geom: ImageGeometry,
        dt_s: float = 0.02,
        T_meas: np.ndarray | None = None,
    ) -> None:
        """Eq. 8: the horizontal vessel centre (pixels) mapped to the base frame with the
        pose at acquisition; the probe centre is steered over that point. ``dt_s``: time since
        the previous image (the image-driven lateral integral); ``T_meas``: the probe pose read
        out now (the integral's delay compensation, ``integral_pos_predict``)."""
        if centroid_uv is None:
            return
        u = float(centroid_uv[0])
        p = self.params
        if p.integral_pos_per_s > 0 and p.integral_pos_source == "image":
            off_img = (u - (geom.width_px - 1) / 2.0) * geom.spacing_x_mm
            if p.integral_pos_predict and T_meas is not None:
                T_acq = np.asarray(T_base_flange_acq, float) @ np.asarray(T_flange_probe, float)
                off_img -= float(np.dot(np.asarray(T_meas, float)[:3, 3] - T_acq[:3, 3], T_acq[:3, 0]))
            lim = p.integral_pos_max_mm
            self.x_int = float(np.clip(self.x_int + p.integral_pos_per_s * off_img * dt_s, -lim, lim))
        v_mid = (geom.height_px - 1) / 2.0
        point = pixels_to_base_mm(np.array([[u, v_mid]]), T_base_flange_acq, T_flange_probe, geom)[0]
        if np.all(np.isfinite(point)):
            self.centre_point = point

    def start_moving(self, T_meas: np.ndarray) -> None:
        self.moving = True
        self.march_point = np.asarray(T_meas, float)[:3, 3].copy()

    def target(self, T_meas: np.ndarray, dt_s: float) -> np.ndarray:
        """Set-point for the next control period."""
        p = self.params
        T_meas = np.asarray(T_meas, float)
        goal = getattr(self, "_R_goal", None)
        if goal is not None:
            self.R_cmd = rotation_toward(self.R_cmd, goal, np.radians(p.max_turn_rate_deg_s) * dt_s)
        x_ax, y_ax = self.R_cmd[:, 0], self.R_cmd[:, 1]
        self.y_axis = y_ax.copy()
        pos = T_meas[:3, 3].copy()
        # marching along Y_p (integrated set-point, anti-windup on the lead)
        if self.moving:
            self.march_point = self.march_point + p.speed_mm_s * dt_s * y_ax
            lead = float(np.dot(self.march_point - pos, y_ax))
            if lead > p.max_lead_mm:
                self.march_point = self.march_point - (lead - p.max_lead_mm) * y_ax
                lead = p.max_lead_mm
            pos = pos + lead * y_ax
        # centring along X_p (Eq. 8), relative to the measured pose
        if self.centre_point is not None:
            off = float(np.dot(self.centre_point - T_meas[:3, 3], x_ax))
            off = float(np.clip(p.centring_gain * off, -p.max_centring_step_mm, p.max_centring_step_mm))
            if p.integral_pos_per_s > 0 and p.integral_pos_source == "tick":
                self.x_int = float(
                    np.clip(
                        self.x_int + p.integral_pos_per_s * off * dt_s, -p.integral_pos_max_mm, p.integral_pos_max_mm
                    )
                )
            pos = pos + (off + self.x_int) * x_ax
        R_out = self.R_cmd
        if p.integral_rot_per_s > 0:
            e = _so3_log(T_meas[:3, :3].T @ self.R_cmd)
            near = np.linalg.norm(e) < np.radians(p.integral_rot_band_deg)
            w = self.w_int + p.integral_rot_per_s * e * dt_s if near else self.w_int
            lim = np.radians(p.integral_rot_max_deg)
            n = np.linalg.norm(w)
            self.w_int = w if n <= lim else w * (lim / n)
            R_out = self.R_cmd @ _so3_exp(self.w_int)
        return make_transform(R_out, pos)


def T_phantom_probe(T_base_phantom: np.ndarray, T_base_probe: np.ndarray) -> np.ndarray:
    return invert_transform(T_base_phantom) @ T_base_probe


def _so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a small correction; a half turn gives no meaningful one."""
    w = so3_log(R)
    return np.zeros(3) if np.linalg.norm(w) > np.pi - 1e-6 else w


_so3_exp = so3_exp
