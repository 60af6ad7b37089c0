"""Fast phantom B-mode simulator (convolution model with view-dependent effects).

A frame is rendered in five stages, each a method of :class:`Simulator` that can
be run and tested on its own (see README "Simulator"):

1. Geometry (:meth:`Simulator.frame_geometry`): the probe indentation per
   column, which columns couple to the gel, the vessels' segments near the
   image plane with their flattening and pixel boxes, the layer interfaces per
   column and the bubbles the plane cuts. Pixels map to points of the
   *undeformed* phantom (tissue above ``compression_depth_mm`` is compressed).
2. Scatter (:meth:`Simulator.scatter_field`): a complex Gaussian scatterer field
   frozen in the phantom's 3-D space (a hashed lattice, so the same place always
   gives the same speckle), summed over world-anchored elevation samples
   weighted by the slice profile (out-of-plane motion decorrelates the speckle
   over about the slice thickness). Per region: echogenicity, scatterer density
   and striation; slowly varying pulp density and sparse flocs in the gel. Lumen
   and wall are mixed in by partial volume: per elevation sample (a vessel that
   crosses the slice obliquely has a blurred edge) and over the part of the PSF
   the pixel grid cannot resolve plus the pixel's own cell, so the echo rises
   over the PSF width at a lumen edge as a physics simulator's does. Specular
   wall lines (R |cos|^n to the beam, n = 4 unless a vessel says otherwise), grazing-edge and bubble losses. Per region
   too: attenuation (a layer may attenuate more than the tissue).
3. Point-spread function (:meth:`Simulator.apply_psf`): separable Gaussian;
   axial width from the bandwidth (shrinks with frequency), lateral width from
   frequency and transmit focus with a weak waist (dynamic receive focusing),
   per row.
4. Attenuation and gain (:meth:`Simulator.attenuation_and_gain`): attenuation
   integrated along each beam (column) with the local coefficient (fluid barely
   attenuates: posterior enhancement; bubbles shadow), TGC (settable slope,
   compensating the nominal loss by default) and focal gain; an electronic
   noise floor is added before TGC, so it rises with depth. Optionally
   (:meth:`Simulator.add_reverberation`, ``TissueParams.reverberation_db``) the
   first reverberation between the probe face and the tissue: the echo of depth
   z / 2 shown again at depth z, one source of the haze in real lumens.
5. Masks (:meth:`Simulator.lumen_masks`): the exact lumen cross-section in the
   image plane; pixels whose centre lies within the boundary's sagitta of it
   are supersampled 4x4 and kept when at least half their area is lumen (for the
   others the centre decides the same).

Log compression is linear in dB: ``grey = 255 * (20 log10(A) + gain_db -
reference_db + DR) / DR`` clipped to [0, 255]; invert with
``A = 10 ** ((grey * DR / 255 - DR - gain_db + reference_db) / 20)``.

The numba kernels live in :mod:`usseg.sim_kernels`; they read NamedTuples whose
field names are the contract.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numba
import numpy as np

# numba picks its threading layer (TBB, then OpenMP, then workqueue); OpenMP is
# 1.6x faster than workqueue here. GNU OpenMP aborts a *forked* child of a process
# that already ran parallel code, so usseg's process pools use "spawn".
from . import sim_kernels as K
from .geometry import ImageGeometry, invert_transform
from .phantom import CylinderSurface, Phantom
from .settings import AcquisitionSettings, SettingsError

REFERENCE_DB = 30.0  # white point: 20log10 of the envelope that maps to grey 255 at gain 0 (tissue ~32 dB below)
SPEED_OF_SOUND_M_S = 1540.0
LATTICE_MM = 0.12  # scatterer cell size (below the pixel size)
ELEVATION_STEP_MM = 0.3  # spacing of the world-anchored elevation samples
N_ELEVATION = 4  # 4 at 0.3 mm decorrelate out of plane as 5 at 0.25 mm did (within 2 %), 20 % cheaper
ELEVATION_FOCUS_MM = 18.0  # elevation lens focus (L11-5v-like)
NOISE_DB = -70.0  # electronic noise floor relative to the tissue echo before TGC
REVERB_SPREAD_MM = 0.5  # lateral spread of a reverberation: two more passes through the beam
MAX_VESSELS = K.MAX_VESSELS
COARSE_STEP_PX = 8  # grid of the slowly varying texture (bilinearly resized)
_NOISE = (np.random.default_rng(20211).standard_normal((2, K.NOISE_TABLE, K.NOISE_TABLE)) / np.sqrt(2.0)).astype(
    np.float32
)


@dataclass(frozen=True)
class Effects:
    """Each physical effect can be switched off (for tests and ablations)."""

    speckle: bool = True
    psf: bool = True
    attenuation: bool = True
    tgc: bool = True
    specular: bool = True
    enhancement: bool = True  # fluid attenuates less than tissue
    shadowing: bool = True  # bubbles and grazing wall edges
    compression: bool = True  # probe indentation deforms tissue and vessels
    elevation: bool = True  # finite slice thickness (out-of-plane decorrelation, partial volume)
    texture: bool = True  # pulp density variation, flocs and striation
    noise: bool = True  # electronic noise floor
    focal_gain: bool = True


@dataclass
class Frame:
    image: np.ndarray  # (H, W) uint8
    mask: np.ndarray  # (H, W) uint8 {0, 1}: lumen of the target vessel(s)
    vessel_masks: dict = field(default_factory=dict)  # name -> (H, W) uint8 {0, 1}
    info: dict = field(default_factory=dict)
    envelope: np.ndarray | None = None  # linear envelope before log compression (float32)


@dataclass(frozen=True)
class FrameGeometry:
    """Result of the geometry stage: everything about where the plane cuts the phantom."""

    settings: AcquisitionSettings
    image: ImageGeometry
    grid: K.Grid
    indentation: K.Indentation
    coupled: np.ndarray  # (W,) bool: the column's face touches the gel (else air: black)
    mean_indent_mm: float
    vessels: K.Vessels
    bubbles: K.Bubbles
    regions: K.Regions

    @property
    def z_rows_mm(self) -> np.ndarray:
        return self.grid.z0_mm + np.arange(self.grid.height_px) * self.grid.dz_mm


# ---------------------------------------------------------------------------------
# PSF model (values measured with the physics report; see benchmarks/physics_report.py)


def lateral_fwhm_mm(frequency_mhz: float, depth_mm: np.ndarray, focus_mm: float) -> np.ndarray:
    """Two-way lateral -6 dB width: smallest near the focus, weak waist.

    With dynamic receive focusing the width is almost constant above the focus
    and grows slowly beyond it (SIMUS: 35 mm / focus = 1.10-1.30).
    """
    w_f = 0.36 * (7.6 / frequency_mhz) ** 0.68
    z = np.asarray(depth_mm, dtype=float)
    near = 1.0 + 0.06 * np.clip((focus_mm - z) / max(focus_mm, 1e-6), 0.0, None) ** 2
    far = 1.0 + 0.16 * np.clip((z - focus_mm) / 15.0, 0.0, None) ** 2
    return w_f * near * far


def axial_fwhm_mm(frequency_mhz: float) -> float:
    """Axial -6 dB width: ~c / (2B) with 65 % fractional bandwidth (SIMUS-matched)."""
    return 0.155 * 7.6 / frequency_mhz


def slice_fwhm_mm(frequency_mhz: float, depth_mm: np.ndarray) -> np.ndarray:
    """Elevation -6 dB slice thickness: ~0.8 mm at the lens focus (18 mm), wider elsewhere."""
    lam = SPEED_OF_SOUND_M_S / (frequency_mhz * 1e3)  # mm
    z = np.asarray(depth_mm, dtype=float)
    return 0.8 * (lam / 0.203) ** 0.5 * np.sqrt(1.0 + ((z - ELEVATION_FOCUS_MM) / 12.0) ** 2)


def _kernel_half_px(sigma_px: float) -> int:
    """Half-width of a sampled Gaussian PSF: taps below 1e-3 of the peak are dropped
    (they carry < 1e-5 of the energy)."""
    return max(1, int(math.ceil(math.sqrt(2.0 * math.log(1e3)) * sigma_px - 1.0)))


def _gauss_kernel(sigma_px: float, half: int | None = None) -> np.ndarray:
    """Unit-energy sampled Gaussian (keeps the variance of white noise)."""
    if half is None:
        half = _kernel_half_px(sigma_px)
    x = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / max(sigma_px, 1e-3)) ** 2)
    return (k / np.sqrt(np.sum(k * k))).astype(np.float32)


def _unit_sum_gauss(sigma_px: float) -> np.ndarray:
    """Sampled Gaussian that sums to one (a blur that keeps constants)."""
    half = max(1, int(math.ceil(3.0 * sigma_px)))
    x = np.arange(-half, half + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / max(sigma_px, 1e-3)) ** 2)
    return (k / k.sum()).astype(np.float32)


def _unresolved_var_px2(kernel: np.ndarray, sigma_px: float) -> float:
    """Intensity-PSF variance (px^2) that a sampled unit-energy kernel does not carry:
    a PSF narrower than a pixel cannot blur an edge that sits between samples."""
    x = np.arange(len(kernel)) - (len(kernel) - 1) / 2
    carried = float(np.sum(kernel.astype(np.float64) ** 2 * x**2))
    return max(0.5 * sigma_px * sigma_px - carried, 0.0)


@dataclass(frozen=True)
class _Tables:
    """Per-settings tables (cached): PSF kernels, slice widths, edge spreads, blur
    kernels of the attenuation stage and the coarse grid of the slow texture."""

    k_ax: np.ndarray  # (2ha + 1,) float32
    k_lat: np.ndarray  # (H, 2hl + 1) float32, one lateral kernel per row
    slice_sigma_mm: np.ndarray  # (H,)
    edge_sigma_x_mm: np.ndarray  # (H,)
    edge_sigma_z_mm: float
    k_alpha: np.ndarray  # lateral blur of the excess attenuation (transmit beam width)
    k_loss: np.ndarray  # lateral blur of the transmission loss
    coarse_probe_mm: np.ndarray  # (N, 3) probe-frame points of the slow texture's coarse grid
    coarse_shape: tuple


def _settings_tables(settings: AcquisitionSettings, psf_on: bool) -> _Tables:
    geom = settings.geometry()
    dx, dz = geom.spacing_x_mm, geom.spacing_z_mm
    z = geom.eps0_mm + (np.arange(geom.height_px) + 0.5) * dz
    sig_ax = axial_fwhm_mm(settings.frequency_mhz) / 2.355 / dz
    k_ax = _gauss_kernel(sig_ax)
    sig_lat = lateral_fwhm_mm(settings.frequency_mhz, z, settings.focus_mm) / 2.355 / dx
    hl = _kernel_half_px(float(sig_lat.max()))
    k_lat = np.stack([_gauss_kernel(float(s), hl) for s in sig_lat])
    # edge spread not carried by the sampled PSF, plus the partial volume of the pixel's own cell
    if psf_on:
        res_x = np.array([_unresolved_var_px2(k_lat[i], float(s)) for i, s in enumerate(sig_lat)])
        res_z = _unresolved_var_px2(k_ax, sig_ax)
    else:
        res_x, res_z = np.zeros(geom.height_px), 0.0
    us = np.arange(0, geom.width_px + COARSE_STEP_PX, COARSE_STEP_PX)
    vs = np.arange(0, geom.height_px + COARSE_STEP_PX, COARSE_STEP_PX)
    U, V = np.meshgrid(us, vs)
    xp = -geom.array_length_mm / 2 + (U.ravel() + 0.5) * dx
    zp = geom.eps0_mm + (V.ravel() + 0.5) * dz
    return _Tables(
        k_ax=k_ax,
        k_lat=np.ascontiguousarray(k_lat),
        slice_sigma_mm=slice_fwhm_mm(settings.frequency_mhz, z) / 2.355,
        edge_sigma_x_mm=np.sqrt(res_x + 1.0 / 12.0) * dx,
        edge_sigma_z_mm=float(np.sqrt(res_z + 1.0 / 12.0) * dz),
        k_alpha=_unit_sum_gauss(0.8 / dx),  # the transmit beam is ~1-2 mm wide at depth
        k_loss=_unit_sum_gauss(0.3 / dx),
        coarse_probe_mm=np.column_stack([xp, np.zeros_like(xp), zp]),
        coarse_shape=U.shape,
    )


# ---------------------------------------------------------------------------------


class Simulator:
    """Renders B-mode frames of one phantom; cheap to construct, reusable."""

    def __init__(self, phantom: Phantom, effects: Effects = Effects()):
        self.phantom = phantom
        self.effects = effects
        vessels = list(phantom.vessels)
        if len(vessels) > MAX_VESSELS:
            raise SettingsError(f"at most {MAX_VESSELS} vessels per phantom, got {len(vessels)}")
        self._vessels = vessels
        self._seg_a, self._seg_b, self._seg_r0, self._seg_r1, self._seg_v = _polyline_segments(vessels)
        self._vmax_r = np.array([v.radii.max() for v in vessels]) if vessels else np.zeros(0)
        self._compliance = np.array([v.compliance for v in vessels], dtype=np.float64)
        self._min_r = np.array([v.radii.min() for v in vessels], dtype=np.float64)
        self._wall_mm = np.array([v.wall_thickness_mm for v in vessels], dtype=np.float64)
        per_vessel = np.zeros((5, MAX_VESSELS))  # wall ratio, echogenicity, reflectivity, its exponent; radius
        for k, v in enumerate(vessels):
            per_vessel[:, k] = (
                v.wall_thickness_mm / v.radii.mean(),
                v.wall_echogenicity,
                v.wall_reflectivity,
                v.wall_specular_exponent,
                v.radii.max(),
            )
        self._wall_ratio, self._wall_echo, self._wall_refl, self._wall_spec_n, self._max_r = (
            np.ascontiguousarray(x) for x in per_vessel
        )
        refl = phantom.reflectors
        self._bub_c = np.array([b.center_mm for b in refl], dtype=np.float64).reshape(-1, 3)
        self._bub_r = np.array([b.radius_mm for b in refl], dtype=np.float64)
        self._bub_R = np.array([b.reflectivity for b in refl], dtype=np.float64)
        self._region_texture = _region_texture(phantom)
        self._tables: dict[tuple, _Tables] = {}

    # -- stage 1: geometry -----------------------------------------------------------
    def indentation_mm(self, T_world_probe: np.ndarray, geom: ImageGeometry) -> np.ndarray:
        """Per-column indentation of the probe face into the surface (mm, along z_p)."""
        xs = -geom.array_length_mm / 2 + (np.arange(geom.width_px) + 0.5) * geom.spacing_x_mm
        face = T_world_probe[:3, 0][None] * xs[:, None] + T_world_probe[:3, 3][None]
        h = self.phantom.surface.height_mm(face[:, 0], face[:, 1])
        cos_down = max(-float(T_world_probe[2, 2]), 0.2)  # probe z vs world -z
        return (h - face[:, 2]) / cos_down

    def frame_geometry(
        self, T_world_probe: np.ndarray, settings: AcquisitionSettings, indentation_mm: float | None = None
    ) -> FrameGeometry:
        """Where the image plane cuts the phantom under ``T_world_probe`` (stage 1)."""
        settings.validate()
        T = np.asarray(T_world_probe, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise SettingsError("probe pose must be a finite 4x4 transform (it contains NaN or inf)")
        geom = settings.geometry()
        W = geom.width_px
        dx, dz = geom.spacing_x_mm, geom.spacing_z_mm
        col = self.indentation_mm(T, geom) if indentation_mm is None else np.full(W, float(indentation_mm))
        # columns whose face touches the gel; pressed soft tissue bulges up and
        # conforms to the face, widening the contact beyond the rigid geometry
        touching = col > -0.3
        mean_indent = float(np.mean(col[touching])) if touching.any() else 0.0
        coupled = col > -(0.3 + 0.6 * max(mean_indent, 0.0))
        grid = K.Grid(
            rot=np.ascontiguousarray(T[:3, :3]),
            origin_mm=np.ascontiguousarray(T[:3, 3]),
            width_px=int(W),
            height_px=int(geom.height_px),
            dx_mm=float(dx),
            dz_mm=float(dz),
            x0_mm=float(-geom.array_length_mm / 2 + 0.5 * dx),
            z0_mm=float(geom.eps0_mm + 0.5 * dz),
        )
        dent = K.Indentation(
            np.ascontiguousarray(col, dtype=np.float64),
            float(self.phantom.tissue.compression_depth_mm),
            bool(self.effects.compression),
        )
        T_pw = invert_transform(T)
        return FrameGeometry(
            settings=settings,
            image=geom,
            grid=grid,
            indentation=dent,
            coupled=coupled,
            mean_indent_mm=mean_indent,
            vessels=self._vessel_set(T, T_pw, mean_indent, geom),
            bubbles=self._near_bubbles(T_pw, geom),
            regions=self._regions(T, col, geom),
        )

    def _vessel_set(
        self, T_world_probe: np.ndarray, T_pw: np.ndarray, mean_indent_mm: float, geom: ImageGeometry
    ) -> K.Vessels:
        """Flattening per vessel from the tissue strain, and the segments near the plane with their pixel boxes."""
        tis = self.phantom.tissue
        n = MAX_VESSELS
        n_v = len(self._vessels)
        strain = max(mean_indent_mm, 0.0) / tis.compression_depth_mm if self.effects.compression else 0.0
        flat = np.zeros(n)
        flat[:n_v] = np.clip(1.5 * self._compliance * strain, 0.0, 0.7)
        widen = tis.lateral_bulge_ratio * flat
        reach = self._vmax_r * (1 + widen[:n_v]) + self._wall_mm + 1.0
        grid_mm = np.array(
            [geom.array_length_mm / 2, geom.depth_mm, geom.eps0_mm, geom.spacing_x_mm, geom.spacing_z_mm]
        )
        a, d, il2, n1, r0, r1, sin_el, lo, hi, box = K.select_segments(
            self._seg_a,
            self._seg_b,
            self._seg_v,
            self._seg_r0,
            self._seg_r1,
            reach,
            np.ascontiguousarray(T_world_probe),
            np.ascontiguousarray(T_pw),
            grid_mm,
            geom.width_px,
            geom.height_px,
            float(mean_indent_mm),
        )
        return K.Vessels(
            n_vessels=n_v,
            seg_a=a,
            seg_d=d,
            seg_il2=il2,
            seg_n1=n1,
            seg_r0=r0,
            seg_r1=r1,
            seg_sin_el=sin_el,
            seg_lo=lo,
            seg_hi=hi,
            flat=flat,
            widen=widen,
            wall_ratio=self._wall_ratio,
            wall_echo=self._wall_echo,
            wall_refl=self._wall_refl,
            wall_spec_n=self._wall_spec_n,
            box=box,
            max_radius_mm=self._max_r,
        )

    def _near_bubbles(self, T_pw: np.ndarray, geom: ImageGeometry) -> K.Bubbles:
        """Only the bubbles the image plane cuts take part in a frame."""
        if len(self._bub_r) == 0:
            return K.Bubbles(self._bub_c, self._bub_r, self._bub_R)
        c = self._bub_c @ T_pw[:3, :3].T + T_pw[:3, 3]
        r = self._bub_r
        keep = (
            (np.abs(c[:, 1]) < r + 0.3)
            & (np.abs(c[:, 0]) < geom.array_length_mm / 2 + r)
            & (c[:, 2] < geom.depth_mm + r + 20)
        )
        return K.Bubbles(
            np.ascontiguousarray(self._bub_c[keep]).reshape(-1, 3),
            np.ascontiguousarray(r[keep]),
            np.ascontiguousarray(self._bub_R[keep]),
        )

    def _regions(self, T: np.ndarray, col_delta: np.ndarray, geom: ImageGeometry) -> K.Regions:
        """Where each tissue interface crosses each image column (display rows,
        after compression), its brightness factor (cos of the angle to the beam),
        and the per-region texture."""
        layers = self.phantom.layers
        W = geom.width_px
        tex = self._region_texture
        if not layers:
            z = np.zeros((0, W))
            return K.Regions(z, z, np.zeros(0), np.zeros(0), *tex)
        xs = -geom.array_length_mm / 2 + (np.arange(W) + 0.5) * geom.spacing_x_mm
        R, t = T[:3, :3], T[:3, 3]
        L = self.phantom.tissue.compression_depth_mm
        delta = np.clip(col_delta, 0.0, None) if self.effects.compression else np.zeros(W)
        r22 = R[2, 2] if abs(R[2, 2]) > 1e-3 else -1e-3
        rows = np.empty((len(layers), W))
        for k, lay in enumerate(layers):
            zu = (-lay.depth_mm - t[2] - R[2, 0] * xs) / r22
            for _ in range(4):  # fixed point on the wavy sheet
                qx = R[0, 0] * xs + R[0, 2] * zu + t[0]
                qy = R[1, 0] * xs + R[1, 2] * zu + t[1]
                zu = (lay.height_mm(qx, qy) - t[2] - R[2, 0] * xs) / r22
            D = zu + delta
            zd = np.where(D < L, D * (1.0 - delta / L), D - delta)
            rows[k] = (zd - geom.eps0_mm) / geom.spacing_z_mm - 0.5
        slope = np.asarray(np.gradient(rows, axis=1)) * geom.spacing_z_mm / geom.spacing_x_mm
        cos = 1.0 / np.sqrt(1.0 + slope**2)
        refl = np.array([lay.reflectivity for lay in layers], dtype=np.float64)
        th = np.array([max(lay.thickness_mm / geom.spacing_z_mm, 1.0) for lay in layers], dtype=np.float64)
        return K.Regions(np.ascontiguousarray(rows), np.ascontiguousarray(cos), refl, th, *tex)

    # -- stage 2: scatter ------------------------------------------------------------
    def _tables_for(self, settings: AcquisitionSettings) -> _Tables:
        key = (
            settings.frequency_mhz,
            settings.focus_mm,
            settings.depth_mm,
            settings.height_px,
            settings.width_px,
            settings.array_length_mm,
            settings.eps0_mm,
        )
        if key not in self._tables:
            if len(self._tables) > 16:
                self._tables.clear()
            self._tables[key] = _settings_tables(settings, self.effects.psf)
        return self._tables[key]

    def scatter_field(self, fg: FrameGeometry) -> K.ScatterField:
        """Complex scatter amplitude of every pixel before the PSF (stage 2)."""
        fx = self.effects
        grid = fg.grid
        H, W = grid.height_px, grid.width_px
        out = K.ScatterField(
            re=np.empty((H, W), np.float32),
            im=np.empty((H, W), np.float32),
            alpha=np.empty((H, W), np.float32),
            loss=np.empty((H, W), np.float32),
            rho=np.empty((max(fg.vessels.n_vessels, 1), H, W), np.float32),
            inside=np.empty((H, W), np.uint8),
        )
        sw = K.Switches(bool(fx.speckle), bool(fx.specular), bool(fx.shadowing), bool(fx.texture), bool(fx.enhancement))
        K.scatter_kernel(
            grid,
            fg.indentation,
            fg.vessels,
            fg.bubbles,
            self._block(),
            fg.regions,
            self._texture(fg),
            sw,
            numba.get_num_threads(),
            out,
        )
        # columns not coupled to the gel (air under the probe edge) stay black
        if not fg.coupled.all():
            out.re[:, ~fg.coupled] = 0.0
            out.im[:, ~fg.coupled] = 0.0
        return out

    def _block(self) -> K.Block:
        surf = self.phantom.surface
        return K.Block(
            cylinder=isinstance(surf, CylinderSurface),
            radius_mm=float(getattr(surf, "radius_mm", 0.0)),
            bottom_mm=float(self.phantom.bottom_mm),
            half_x_mm=float(self.phantom.half_size_mm[0]),
            half_y_mm=float(self.phantom.half_size_mm[1]),
        )

    def _texture(self, fg: FrameGeometry) -> K.Texture:
        tis = self.phantom.tissue
        tab = self._tables_for(fg.settings)
        grid = fg.grid
        offset0, weights = self._slice_weights(grid, tab.slice_sigma_mm)
        if self.effects.texture:
            lowfreq = self._lowfreq_echo(grid, tab)
        else:
            lowfreq = np.ones((grid.height_px, grid.width_px), np.float32)
        return K.Texture(
            seed=int(self.phantom.seed),
            lattice_mm=LATTICE_MM,
            floc_cell_mm=float(tis.clump_size_mm),
            floc_p=float(tis.clump_probability),
            floc_gain=float(tis.clump_gain),
            lumen_echo=float(tis.lumen_echogenicity),
            alpha_tissue=float(tis.attenuation_db_cm_mhz),
            lowfreq=lowfreq,
            el_step_mm=ELEVATION_STEP_MM,
            el_offset0_mm=offset0,
            el_weights=weights,
            edge_sigma_x_mm=tab.edge_sigma_x_mm,
            edge_sigma_z_mm=tab.edge_sigma_z_mm,
        )

    def _slice_weights(self, grid: K.Grid, sigma_mm: np.ndarray) -> tuple[float, np.ndarray]:
        """Elevation samples sit at multiples of ELEVATION_STEP_MM along the probe's
        elevation axis in the phantom (world-anchored), so moving the probe out of
        plane re-weights the same scatterers. Every pixel of the plane has the same
        elevation coordinate, so the offsets are shared; weights [row, sample] are
        the Gaussian slice profile, unit energy per pixel."""
        if not self.effects.elevation:
            return 0.0, np.ones((grid.height_px, 1))
        se = float(grid.origin_mm @ grid.rot[:, 1]) / ELEVATION_STEP_MM
        frac = se - math.floor(se)
        off = (np.arange(N_ELEVATION) - (N_ELEVATION - 1) // 2 - frac) * ELEVATION_STEP_MM
        w = np.exp(-0.5 * (off[None, :] / sigma_mm[:, None]) ** 2)
        w /= np.sqrt(np.sum(w * w, axis=1, keepdims=True))
        return float(off[0]), np.ascontiguousarray(w)

    def _lowfreq_echo(self, grid: K.Grid, tab: _Tables) -> np.ndarray:
        """Slowly varying echogenicity (pulp density) on a coarse grid, bilinearly resized."""
        import cv2

        tis = self.phantom.tissue
        q = tab.coarse_probe_mm @ grid.rot.T + grid.origin_mm
        seed = int(self.phantom.seed)
        n = K.pulp_noise(np.ascontiguousarray(q), tis.variation_scale_mm, np.int64(seed))
        g = np.exp(tis.density_variation * 1.6 * n).astype(np.float32).reshape(tab.coarse_shape)
        ny, nx = tab.coarse_shape
        full = cv2.resize(g, (nx * COARSE_STEP_PX, ny * COARSE_STEP_PX), interpolation=cv2.INTER_LINEAR)
        off = COARSE_STEP_PX // 2
        return np.ascontiguousarray(full[off : off + grid.height_px, off : off + grid.width_px])

    # -- stage 3: PSF ----------------------------------------------------------------
    def apply_psf(self, field: K.ScatterField, fg: FrameGeometry) -> tuple[np.ndarray, np.ndarray]:
        """Axial then depth-dependent lateral Gaussian PSF of the complex field (stage 3)."""
        if not self.effects.psf:
            return field.re, field.im
        tab = self._tables_for(fg.settings)
        re = np.empty_like(field.re)
        im = np.empty_like(field.im)
        K.psf_kernel(field.re, field.im, tab.k_ax, tab.k_lat, re, im)
        return re, im

    # -- stage 4: attenuation and gain -----------------------------------------------
    def attenuation_and_gain(
        self, field: K.ScatterField, fg: FrameGeometry
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Amplitude factors (stage 4): per pixel, the loss beyond the nominal tissue
        attenuation (enhancement below fluid, shadows below bubbles and grazing
        walls); per row, the nominal round-trip attenuation and TGC with focal gain."""
        fx = self.effects
        tis = self.phantom.tissue
        st = fg.settings
        f = st.frequency_mhz
        z = fg.z_rows_mm
        dz_cm = fg.grid.dz_mm / 10.0
        H, W = field.re.shape
        if fx.attenuation or fx.shadowing:
            db_per_alpha = 2.0 * f * dz_cm if fx.attenuation else 0.0
            tab = self._tables_for(st)
            loss = field.loss if fx.shadowing else np.zeros_like(field.loss)
            extra_db = np.empty((H, W), np.float32)
            K.excess_loss_kernel(
                field.alpha,
                loss,
                np.float32(tis.attenuation_db_cm_mhz),
                db_per_alpha,
                tab.k_alpha,
                tab.k_loss,
                extra_db,
            )
            att = np.exp(extra_db * np.float32(-np.log(10.0) / 20.0))
        else:
            att = np.ones((H, W), np.float32)
        nominal_db = 2.0 * f * tis.attenuation_db_cm_mhz * dz_cm * (np.arange(H) + 1.0) if fx.attenuation else 0.0 * z
        gain_db = np.zeros(H)
        if fx.focal_gain:
            dof = 7.0 * (SPEED_OF_SOUND_M_S / (f * 1e3)) * 2.0**2 + 4.0
            gain_db += 3.0 * np.exp(-(((z - st.focus_mm) / dof) ** 2))
        tgc = st.tgc_slope_db_per_cm
        if tgc is None:
            tgc = 2.0 * tis.attenuation_db_cm_mhz * f if fx.attenuation else 0.0
        if fx.tgc:
            gain_db += tgc * z / 10.0
        row_amp = (10.0 ** (-nominal_db / 20.0)).astype(np.float32)
        return att, row_amp, (10.0 ** (gain_db / 20.0)).astype(np.float32)

    def echo_power(
        self,
        re: np.ndarray,
        im: np.ndarray,
        att: np.ndarray,
        row_amp: np.ndarray,
        row_gain: np.ndarray,
        noise_seed: int = 0,
    ) -> np.ndarray:
        """|A|^2 after attenuation, electronic noise and TGC."""
        noise_amp = 10 ** (NOISE_DB / 20.0) if self.effects.noise else 0.0
        nseed = (int(self.phantom.seed) * 1_000_003 + int(noise_seed)) & 0x7FFFFFFF
        power = np.empty(re.shape, np.float32)
        ox, oy = nseed % K.NOISE_TABLE, (nseed // K.NOISE_TABLE) % K.NOISE_TABLE
        K.echo_power_kernel(re, im, att, row_amp, row_gain, noise_amp, _NOISE, ox, oy, power)
        return power

    def add_reverberation(
        self, power: np.ndarray, fg: FrameGeometry, row_amp: np.ndarray, row_gain: np.ndarray
    ) -> np.ndarray:
        """Echo power plus the first reverberation (stage 4b): what returned from depth z / 2 is reflected by the
        probe face, travels to z / 2 and back once more and arrives as if from depth z, in the same column. It
        has passed the nominal round trip to z / 2 twice and takes the TGC of depth z; two more passes through the
        beam spread it sideways (REVERB_SPREAD_MM). Each row at z shows the row at z / 2, so a layer's copy is
        twice as thick as the layer; reverberations between two different reflectors are left out."""
        level_db = self.phantom.tissue.reverberation_db
        if level_db is None:
            return power
        z = fg.z_rows_mm
        half = np.clip(np.rint((z / 2.0 - fg.grid.z0_mm) / fg.grid.dz_mm).astype(np.int64), 0, len(z) - 1)
        g2 = row_gain.astype(np.float64) ** 2
        per_row = 10.0 ** (level_db / 10.0) * row_amp[half].astype(np.float64) ** 2 * g2 / g2[half]
        copy = cv2.GaussianBlur(power[half], (0, 0), sigmaX=REVERB_SPREAD_MM / fg.grid.dx_mm, sigmaY=0.5)
        return power + copy * per_row[:, None].astype(np.float32)

    # -- stage 5: masks --------------------------------------------------------------
    def lumen_masks(self, field: K.ScatterField, fg: FrameGeometry) -> dict[str, np.ndarray]:
        """Exact lumen cross-section of every vessel (stage 5)."""
        H, W = field.re.shape
        n_v = len(self._vessels)
        dx, dz = fg.grid.dx_mm, fg.grid.dz_mm
        pixel_mm = max(dx, dz)
        # supersampled: pixels whose centre lies within the boundary's sagitta across a pixel
        # (curvature radius >= the smallest semi-axis squared over the largest; x4 margin, >= 0.02 px)
        flat, widen = fg.vessels.flat[:n_v], fg.vessels.widen[:n_v]
        r_mm = np.maximum(self._min_r * (1.0 - flat) ** 2 / (1.0 + widen), dx)
        band = np.maximum(4.0 * pixel_mm**2 / (8.0 * r_mm), 0.02 * pixel_mm) / r_mm
        m = np.zeros((max(n_v, 1), H, W), np.uint8)
        if n_v:
            K.mask_kernel(fg.grid, fg.indentation, fg.vessels, field.rho, np.ascontiguousarray(band), 4, m)
            m[:, :, ~fg.coupled] = 0
        return {ves.name: m[k] for k, ves in enumerate(self._vessels)}

    # -- main entry -----------------------------------------------------------------
    def render(
        self,
        T_world_probe: np.ndarray,
        settings: AcquisitionSettings = AcquisitionSettings(),
        indentation_mm: float | None = None,
        noise_seed: int = 0,
        keep_envelope: bool = False,
    ) -> Frame:
        """Render the frame under ``T_world_probe`` (probe face centre, mm).

        The probe's pose already encodes how deep it presses into the gel;
        ``indentation_mm`` overrides that (e.g. to render a force without moving
        the probe). ``noise_seed`` varies the electronic noise between frames.
        """
        fg = self.frame_geometry(T_world_probe, settings, indentation_mm)
        field = self.scatter_field(fg)
        re, im = self.apply_psf(field, fg)
        att, row_amp, row_gain = self.attenuation_and_gain(field, fg)
        power = self.echo_power(re, im, att, row_amp, row_gain, noise_seed)
        power = self.add_reverberation(power, fg, row_amp, row_gain)
        masks = self.lumen_masks(field, fg)
        target = np.zeros(field.re.shape, np.uint8)
        for ves in self._vessels:
            if ves.is_target:
                target |= masks[ves.name]
        info = {
            "indentation_mm": fg.mean_indent_mm,
            "coupled_fraction": float(fg.coupled.mean()),
            "flattening": {ves.name: float(fg.vessels.flat[k]) for k, ves in enumerate(self._vessels)},
            "reference_db": REFERENCE_DB,
        }
        env = np.sqrt(power) if keep_envelope else None
        return Frame(power_to_grey(power, settings), target, masks, info, env)


def _polyline_segments(vessels: list) -> tuple[np.ndarray, ...]:
    """The vessels' centreline segments (zero-length ones dropped): starts, ends, radii
    at both ends and the vessel each belongs to (ascending)."""
    a: list[np.ndarray] = []
    b: list[np.ndarray] = []
    r0: list[float] = []
    r1: list[float] = []
    owner: list[int] = []
    for k, ves in enumerate(vessels):
        p, r = ves.points, ves.radii
        for i in range(len(p) - 1):
            if np.linalg.norm(p[i + 1] - p[i]) >= 1e-9:
                a.append(p[i])
                b.append(p[i + 1])
                r0.append(r[i])
                r1.append(r[i + 1])
                owner.append(k)
    return (
        np.array(a, dtype=np.float64).reshape(-1, 3),
        np.array(b, dtype=np.float64).reshape(-1, 3),
        np.array(r0, dtype=np.float64),
        np.array(r1, dtype=np.float64),
        np.array(owner, dtype=np.int64),
    )


def _region_texture(phantom: Phantom) -> tuple:
    """Per-region texture arrays (echogenicity, scatterer density, striation
    strength, 1/period, band normal, flags, attenuation) of the gel and of the
    region below each layer."""
    tis = phantom.tissue
    alpha = tis.attenuation_db_cm_mhz
    regions = [(1.0, tis.scatterer_density, tis.striation, tis.striation_period_mm, tis.striation_angle_deg, alpha)]
    for lay in phantom.layers:
        a_below = lay.attenuation_db_cm_mhz_below
        regions.append(
            (
                lay.echogenicity_below,
                lay.scatterer_density_below,
                lay.striation_below,
                lay.striation_period_mm,
                lay.striation_angle_deg,
                alpha if a_below is None else a_below,
            )
        )
    arr = np.array(regions, dtype=np.float64)
    if np.any(arr[:, 1] <= 0.0) or np.any(arr[:, 1] > 1.0) or np.any(arr[:, 3] <= 0.0) or np.any(arr[:, 5] < 0.0):
        raise SettingsError(
            "scatterer density must be in (0, 1], striation period > 0 mm and attenuation >= 0 in every tissue region"
        )
    ang = np.radians(arr[:, 4])
    normal = np.column_stack([-np.sin(ang), np.zeros_like(ang), np.cos(ang)])
    return (
        np.ascontiguousarray(arr[:, 0]),
        np.ascontiguousarray(arr[:, 1]),
        np.ascontiguousarray(arr[:, 2]),
        np.ascontiguousarray(1.0 / arr[:, 3]),
        np.ascontiguousarray(normal),
        bool(np.all(arr[:, 1] >= 1.0)),
        bool(np.any(arr[:, 2] > 0.0)),
        np.ascontiguousarray(arr[:, 5]),
    )


def power_to_grey(power: np.ndarray, settings: AcquisitionSettings) -> np.ndarray:
    """Log compression of the echo power |A|^2, linear in dB."""
    dr = np.float32(settings.dynamic_range_db)
    scale = np.float32(255.0 * 10.0 / np.log(10.0)) / dr  # grey levels per neper of power
    offset = np.float32(255.0) * (np.float32(settings.gain_db - REFERENCE_DB) + dr) / dr
    g = np.log(np.maximum(power, np.float32(1e-24))) * scale + offset
    return np.clip(g + np.float32(0.5), 0, 255).astype(np.uint8)


def envelope_to_grey(envelope: np.ndarray, settings: AcquisitionSettings) -> np.ndarray:
    """Log compression, linear in dB (see module docstring for the inverse)."""
    return power_to_grey(np.square(np.asarray(envelope, np.float32)), settings)


def grey_to_envelope(grey: np.ndarray, settings: AcquisitionSettings) -> np.ndarray:
    """Inverse of :func:`envelope_to_grey` (exact up to quantisation; 0 and 255 are censored)."""
    dr = settings.dynamic_range_db
    return np.power(10.0, (np.asarray(grey, float) * dr / 255.0 - dr - settings.gain_db + REFERENCE_DB) / 20.0)


def grey_mapping(settings: AcquisitionSettings) -> dict:
    """Manifest record of the grey mapping so anyone can invert it."""
    return {
        "kind": "linear_in_db",
        "formula": "grey = clip(round(255 * (20*log10(A) + gain_db - reference_db + dynamic_range_db) / dynamic_range_db), 0, 255)",
        "inverse": "A = 10 ** ((grey * dynamic_range_db / 255 - dynamic_range_db - gain_db + reference_db) / 20)",
        "reference_db": REFERENCE_DB,
    }


def effects_dict(effects: Effects) -> dict:
    return asdict(effects)
