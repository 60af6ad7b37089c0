"""Pilots of a sweep (``eval.interfaces.Pilot``): the paper's controller and a simulated operator.

``RobotPilot`` is Sec. IV-C/D: ring buffer -> Eq. 6 -> target pose (align Y_p
with n_v, Z_p with the surface normal, Eq. 8 centring, 1 cm/s marching once
the buffer is full). ``OperatorPilot`` is the paper's manual baseline: a
sonographer hand-guiding the probe with human limits; the paper's estimator
runs passively on their clouds (e_or^com, e_ra).
"""

from __future__ import annotations

import numpy as np

from usseg.geometry import axis_angle_matrix, make_transform, normalize, probe_rotation
from usseg.phantom import Phantom

from .centerline import CenterlineEstimator, CenterlineFit, CenterlineParams
from .interfaces import Observation
from .planner import PlannerParams, PosePlanner


class RobotPilot:
    """The paper's controller: ring buffer -> Eq. 6 -> pose (Sec. IV-C/D)."""

    def __init__(
        self,
        centerline: CenterlineParams,
        planner: PlannerParams,
        T_start_base: np.ndarray,
        surface_normal_base: np.ndarray,
    ):
        # the probe presses along the surface normal: the lumen flattens along it
        self.estimator = CenterlineEstimator(
            centerline, initial_direction=T_start_base[:3, 1], compression_axis=surface_normal_base
        )
        self.planner = PosePlanner(planner, surface_normal_base, T_start_base)
        self.fit: CenterlineFit | None = None
        self._t_last: float | None = None

    def observe(self, obs: Observation) -> None:
        dt = 1.0 / 50.0 if self._t_last is None else max(obs.t_s - self._t_last, 0.0)
        self._t_last = obs.t_s
        if obs.cloud_base_mm is not None and self.estimator.push(obs.cloud_base_mm):
            if self.estimator.buffer.full:
                self.fit = self.estimator.update()
                self.planner.observe_fit(self.fit.direction)
                if not self.planner.moving:
                    self.planner.start_moving(obs.T_meas)
        gated = obs.cloud_base_mm is not None and self.estimator.gated
        if not gated:  # a blob off the vessel's axis does not steer the centring either
            self.planner.observe_centroid(
                obs.centroid_uv, obs.T_base_flange_acq, obs.T_flange_probe, obs.geom, dt, T_meas=obs.T_meas
            )

    @property
    def moving(self) -> bool:
        return self.planner.moving

    def target(self, T_meas: np.ndarray, dt_s: float, t_s: float) -> np.ndarray:
        return self.planner.target(T_meas, dt_s)

    def buffer_clouds(self) -> list[np.ndarray]:
        return self.estimator.buffer.clouds


class OperatorPilot:
    """A sonographer hand-guiding the probe along the vessel (the paper's manual baseline).

    Visual feedback with human limits: the operator perceives the lateral
    offset of the vessel in the image with a dead band and noise, and the
    vessel's direction with a bias that drifts (random walk), corrects both
    slowly, moves at a roughly constant but wandering speed, and adds hand
    tremor (8-12 Hz). The operator has no radius estimate of their own; the
    evaluator still runs the paper's estimator passively on the clouds (the
    paper fed the manual sweeps' clouds to its optimiser) for e_or^com, e_ra.
    """

    tremor_hz = 9.0
    tremor_mm = 0.25
    tremor_deg = 0.4
    heading_drift_deg_sqrt_s = 4.0
    heading_bias_max_deg = 20.0
    heading_gain_per_s = 1.0
    centring_deadband_mm = 3.0
    centring_noise_mm = 0.8
    centring_drift_mm_sqrt_s = 2.0
    centring_bias_max_mm = 8.0
    centring_gain_per_s = 1.2
    speed_wander = 0.3

    def __init__(
        self,
        centerline: CenterlineParams,
        speed_mm_s: float,
        T_start_base: np.ndarray,
        surface_normal_base: np.ndarray,
        phantom: Phantom,
        T_base_phantom: np.ndarray,
        rng: np.random.Generator,
    ):
        self.speed_mm_s = float(speed_mm_s)
        self.rng = rng
        self.n_s = normalize(surface_normal_base)
        self.R_bp = T_base_phantom[:3, :3]
        self.T_phantom_base = np.linalg.inv(T_base_phantom)
        self.vessel = phantom.targets[0]
        self.estimator = CenterlineEstimator(
            centerline, initial_direction=T_start_base[:3, 1], compression_axis=self.n_s
        )
        self.fit: CenterlineFit | None = None
        self.R = T_start_base[:3, :3].copy()
        self.heading_bias = 0.0
        self.centre_bias = 0.0
        self.speed_factor = 1.0
        self.phase = rng.uniform(0, 2 * np.pi, 3)
        self.offset_perceived = 0.0
        self.moving = False
        self.hand = None

    def observe(self, obs: Observation) -> None:
        cloud_base, centroid_uv, geom = obs.cloud_base_mm, obs.centroid_uv, obs.geom
        if cloud_base is not None and self.estimator.push(cloud_base) and self.estimator.buffer.full:
            self.fit = self.estimator.update()
        if not self.moving and len(self.estimator.buffer) >= self.estimator.buffer.size:
            self.moving = True
        if centroid_uv is not None:
            off = (float(centroid_uv[0]) - (geom.width_px - 1) / 2.0) * geom.spacing_x_mm
            self.offset_perceived = off + self.rng.normal(0.0, self.centring_noise_mm)

    def target(self, T_meas: np.ndarray, dt: float, t_s: float) -> np.ndarray:
        rng = self.rng
        z = -self.n_s
        # drifts
        self.heading_bias = float(
            np.clip(
                self.heading_bias + rng.normal(0, self.heading_drift_deg_sqrt_s * np.sqrt(dt)),
                -self.heading_bias_max_deg,
                self.heading_bias_max_deg,
            )
        )
        self.centre_bias = float(
            np.clip(
                self.centre_bias + rng.normal(0, self.centring_drift_mm_sqrt_s * np.sqrt(dt)),
                -self.centring_bias_max_mm,
                self.centring_bias_max_mm,
            )
        )
        self.speed_factor = float(np.clip(self.speed_factor + rng.normal(0, self.speed_wander * np.sqrt(dt)), 0.5, 1.5))
        # heading: turn about z towards the (biased) perceived vessel direction
        q = self.T_phantom_base[:3, :3] @ T_meas[:3, 3] + self.T_phantom_base[:3, 3]
        _, _, _, tan = self.vessel.closest(q[None])
        t_b = self.R_bp @ tan[0]
        t_b = normalize(t_b - np.dot(t_b, z) * z)
        y = self.R[:, 1]
        if np.dot(t_b, y) < 0:
            t_b = -t_b
        err = np.degrees(np.arctan2(np.dot(np.cross(y, t_b), z), np.dot(y, t_b))) + self.heading_bias
        turn = np.radians(err) * min(1.0, self.heading_gain_per_s * dt)
        R_goal = probe_rotation(self.R[:, 1], z)
        R_new = axis_angle_matrix(z, turn) @ R_goal
        self.R = R_new
        tremor = np.sin(2 * np.pi * self.tremor_hz * t_s + self.phase)
        R_out = axis_angle_matrix(z, np.radians(self.tremor_deg) * tremor[0]) @ self.R
        pos = T_meas[:3, 3].copy()
        x_ax, y_ax = R_out[:, 0], R_out[:, 1]
        if self.hand is None:
            self.hand = pos.copy()
        if self.moving:
            # the hand advances at the (wandering) speed; the probe is dragged behind it
            self.hand = self.hand + y_ax * self.speed_mm_s * self.speed_factor * dt
            lead = float(np.clip(np.dot(self.hand - pos, y_ax), -4.0, 4.0))
            self.hand = pos + lead * y_ax + (self.hand - pos - np.dot(self.hand - pos, y_ax) * y_ax)
            pos = pos + lead * y_ax
        off = self.offset_perceived + self.centre_bias
        if abs(off) > self.centring_deadband_mm:
            pos = pos + x_ax * (off - np.sign(off) * self.centring_deadband_mm) * min(
                1.0, self.centring_gain_per_s * 0.1
            )
        pos = pos + x_ax * self.tremor_mm * tremor[1] + y_ax * self.tremor_mm * tremor[2]
        return make_transform(R_out, pos)

    def buffer_clouds(self) -> list[np.ndarray]:
        return self.estimator.buffer.clouds
