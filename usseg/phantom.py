"""The 3D scene the simulator images: a gelatin phantom with vessels.

Phantom frame {w}: x, y horizontal, z up, millimetres. The contact surface's
highest point is z = 0 and the tissue lies below it (z < 0). The paper's
phantom is gelatin (175 g/L) with 3-5 g/L paper pulp as scatterers; its
texture is modelled as fully developed speckle whose local echogenicity varies
slowly (uneven pulp density) with sparse bright clumps (pulp flocs). Vessels are
tubes around a polyline centreline with an anechoic, fluid-filled lumen and an
echogenic wall; air bubbles (strong reflectors) cast shadows.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class FlatSurface:
    """A flat gel surface at z = 0 (the paper's phantoms)."""

    kind: str = "flat"

    def height_mm(self, x_mm: ArrayLike, y_mm: ArrayLike) -> np.ndarray:
        return np.zeros_like(np.asarray(x_mm, dtype=float) + np.asarray(y_mm, dtype=float))

    def normal(self, x_mm: float, y_mm: float) -> np.ndarray:
        """Outward unit normal (pointing out of the tissue)."""
        return np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class CylinderSurface:
    """A forearm- or arm-like cylinder with its axis along y, top at z = 0."""

    radius_mm: float = 40.0
    kind: str = "cylinder"

    def height_mm(self, x_mm: ArrayLike, y_mm: ArrayLike) -> np.ndarray:
        x = np.asarray(x_mm, dtype=float) + 0.0 * np.asarray(y_mm, dtype=float)
        r = self.radius_mm
        inside = np.clip(r * r - x * x, 0.0, None)
        return np.sqrt(inside) - r

    def normal(self, x_mm: float, y_mm: float) -> np.ndarray:
        z = float(self.height_mm(x_mm, y_mm))
        n = np.array([float(x_mm), 0.0, z + self.radius_mm])
        return n / np.linalg.norm(n)


Surface = FlatSurface | CylinderSurface


@dataclass(frozen=True)
class TissueParams:
    """Acoustic and mechanical properties of the gel (defaults: gelatin + 4 g/L pulp).

    ``scatterer_density``, ``striation``, ``striation_period_mm`` and
    ``striation_angle_deg`` describe the texture of the region above the first
    layer (the whole gel without layers), with the meaning of the ``*_below``
    fields of :class:`Layer`."""

    pulp_g_per_l: float = 4.0  # paper: 3-5 g/L; sets clump density and texture
    attenuation_db_cm_mhz: float = 0.5
    density_variation: float = 0.25  # std of the slowly varying log-echogenicity (nepers)
    variation_scale_mm: float = 4.0  # correlation length of that variation
    clump_size_mm: float = 0.6  # lattice cell of the floc field (flocs ~0.5 mm across)
    # amplitude of a floc relative to the diffuse speckle. Backscattered intensity goes with the number of
    # fibres per volume; a loose floc of 3-5 g/L pulp holds a few times the mean fibre concentration, so 2
    # (x4 intensity, +6 dB). Gives envelope SNR 1.85-1.87 and Nakagami m 0.85-0.90 over 3-5 g/L and
    # 6-8.5 MHz (physics report): mildly pre-Rayleigh, as sparse-scatterer pulp phantoms are. 3 (x9) gave m 0.58.
    clump_gain: float = 2.0
    lumen_echogenicity: float = 0.006  # water / blood-mimicking fluid clutter: -44 dB of the gel
    # first-order reverberation: the echo from depth z / 2 bounces off the probe face and back once more, so it
    # shows at depth z, in power this many dB below the direct echo of z / 2 (None: none). One source of the haze
    # in real lumens: the fascia above a vessel, copied into it
    reverberation_db: float | None = None
    contact_stiffness_n_per_mm: float = 2.0  # probe force -> surface indentation
    compression_depth_mm: float = 30.0  # depth over which indentation decays to zero
    lateral_bulge_ratio: float = 0.5  # lumen widening per unit of flattening (0.5: incompressible, plane strain)
    # texture of the region above the first Layer (the whole gel when there are no layers); see Layer
    scatterer_density: float = 1.0
    striation: float = 0.0
    striation_period_mm: float = 1.0
    striation_angle_deg: float = 0.0

    @property
    def clump_probability(self) -> float:
        """Chance that one floc cell holds a floc; more pulp, more flocs."""
        return float(np.clip(0.02 * self.pulp_g_per_l, 0.0, 0.3))


@dataclass(frozen=True)
class Reflector:
    """A small strong reflector (an air bubble): bright echo on top, shadow below."""

    center_mm: tuple[float, float, float]
    radius_mm: float = 0.8
    reflectivity: float = 0.9


@dataclass(frozen=True)
class Vessel:
    """A tube around a polyline centreline with per-point lumen radius."""

    centerline_mm: tuple  # ((x, y, z), ...) at least 2 points
    radius_mm: tuple  # one radius per centreline point
    wall_thickness_mm: float = 0.8
    wall_echogenicity: float = 3.0  # diffuse wall backscatter relative to the gel
    wall_reflectivity: float = 0.12  # specular amplitude reflection (latex/gel: 0.02-0.2)
    # the specular echo falls as |cos|^n of the angle between the wall's normal and the beam: 4 lights the
    # wall up to ~60 deg off the beam (a ring); in vivo the carotid's sides stay dark (README, sim vs real)
    wall_specular_exponent: float = 4.0
    compliance: float = 1.0  # how easily it flattens under probe pressure (veins > 1)
    name: str = "vessel"
    is_target: bool = True

    def __post_init__(self) -> None:
        c = np.asarray(self.centerline_mm, dtype=float)
        r = np.asarray(self.radius_mm, dtype=float)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
            raise ValueError("centerline_mm must be a sequence of at least two (x, y, z) points")
        if r.shape != (len(c),):
            raise ValueError(f"radius_mm needs one value per centreline point ({len(c)}), got {r.shape}")
        if np.any(r <= 0):
            raise ValueError("vessel radius must be > 0 mm")

    # -- constructors ---------------------------------------------------------------
    @classmethod
    def straight(cls, start_mm: ArrayLike, end_mm: ArrayLike, radius_mm: float, n_points: int = 2, **kw: Any) -> Vessel:
        t = np.linspace(0.0, 1.0, n_points)[:, None]
        pts = (1 - t) * np.asarray(start_mm, float) + t * np.asarray(end_mm, float)
        return cls(_tup(pts), tuple([float(radius_mm)] * n_points), **kw)

    @classmethod
    def curved(
        cls,
        start_mm: ArrayLike,
        direction: ArrayLike,
        length_mm: float,
        radius_mm: float,
        amplitude_mm: float = 8.0,
        wavelength_mm: float = 120.0,
        step_mm: float = 1.0,
        **kw: Any,
    ) -> Vessel:
        """A sinuous vessel: lateral sine deviation in the horizontal plane."""
        d = np.asarray(direction, float)
        d = d / np.linalg.norm(d)
        side = np.cross([0.0, 0.0, 1.0], d)
        side = side / np.linalg.norm(side)
        s = np.arange(0.0, length_mm + 1e-9, step_mm)
        pts = (
            np.asarray(start_mm, float)
            + s[:, None] * d
            + (amplitude_mm * np.sin(2 * np.pi * s / wavelength_mm))[:, None] * side
        )
        return cls(_tup(pts), tuple([float(radius_mm)] * len(s)), **kw)

    def with_aneurysm(self, center_fraction: float = 0.5, length_mm: float = 20.0, factor: float = 2.0) -> Vessel:
        """Radius bulging smoothly to ``factor`` x over ``length_mm`` (cosine profile)."""
        c = np.asarray(self.centerline_mm, float)
        s = self.arclength_mm
        if len(c) < 16:  # resample so the bulge is resolved
            s_new = np.linspace(0.0, s[-1], max(16, int(s[-1] / 0.5) + 1))
            c = np.column_stack([np.interp(s_new, s, c[:, k]) for k in range(3)])
            r = np.interp(s_new, s, np.asarray(self.radius_mm, float))
            s = s_new
        else:
            r = np.asarray(self.radius_mm, float)
        s0 = center_fraction * s[-1]
        u = np.clip((s - s0) / (length_mm / 2.0), -1.0, 1.0)
        bump = 0.5 * (1.0 + np.cos(np.pi * u))
        r = r * (1.0 + (factor - 1.0) * bump)
        from dataclasses import replace

        return replace(self, centerline_mm=_tup(c), radius_mm=tuple(float(x) for x in r))

    # -- geometry ---------------------------------------------------------------------
    @property
    def points(self) -> np.ndarray:
        return np.asarray(self.centerline_mm, float)

    @property
    def radii(self) -> np.ndarray:
        return np.asarray(self.radius_mm, float)

    @property
    def arclength_mm(self) -> np.ndarray:
        p = self.points
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])

    def closest(self, points_mm: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For (N, 3) points: distance to the centreline, arclength, radius and unit
        tangent at the closest point. Used for ground truth (e_or, e_ra)."""
        P = np.atleast_2d(np.asarray(points_mm, float))
        A, B = self.points[:-1], self.points[1:]
        AB = B - A
        L2 = np.maximum(np.einsum("ij,ij->i", AB, AB), 1e-12)
        t = np.clip(np.einsum("nij,ij->ni", P[:, None, :] - A[None], AB) / L2, 0.0, 1.0)
        Q = A[None] + t[..., None] * AB[None]
        d2 = np.einsum("nij,nij->ni", P[:, None, :] - Q, P[:, None, :] - Q)
        k = np.argmin(d2, axis=1)
        tk = t[np.arange(len(P)), k]
        s_cum = self.arclength_mm
        seg_len = np.sqrt(L2)
        s = s_cum[k] + tk * seg_len[k]
        r = self.radii[k] * (1 - tk) + self.radii[k + 1] * tk
        tangent = AB[k] / seg_len[k][:, None]
        return np.sqrt(d2[np.arange(len(P)), k]), s, r, tangent

    def point_at(self, s_mm: float) -> np.ndarray:
        s = self.arclength_mm
        return np.array([np.interp(s_mm, s, self.points[:, k]) for k in range(3)])

    def tangent_at(self, s_mm: float) -> np.ndarray:
        s = self.arclength_mm
        k = int(np.clip(np.searchsorted(s, s_mm) - 1, 0, len(s) - 2))
        d = self.points[k + 1] - self.points[k]
        return d / np.linalg.norm(d)

    def radius_at(self, s_mm: float) -> float:
        return float(np.interp(s_mm, self.arclength_mm, self.radii))


@dataclass(frozen=True)
class Layer:
    """A tissue interface (fascia) below the surface, a wavy sheet in the
    phantom frame: z = -depth + amplitude * sin(2 pi x / wavelength_x + phase_x)
    * cos(2 pi y / wavelength_y + phase_y). Tissue below it has
    ``echogenicity_below`` (relative to the gel); the sheet itself is a bright
    specular line of ``reflectivity`` and ``thickness_mm``.

    Texture of the region below, as data the renderer's kernel reads per pixel:
    ``echogenicity_below`` scales the speckle amplitude; ``scatterer_density_below``
    is the fraction of scatterer cells (0.12 mm) that hold a scatterer (1: fully
    developed speckle, Rayleigh; 0.1-0.3: sparse scatterers, pre-Rayleigh and
    grainier, e.g. fat or thyroid colloid; amplitude is rescaled so the mean
    intensity stays); ``striation_below`` is the strength of bright bands (muscle
    septa / perimysium: 0 none, 1-3 visible, <= 4) on planes ``striation_period_mm``
    apart whose trace in the phantom x-z plane is tilted ``striation_angle_deg``
    from horizontal (0: parallel to the surface); the bands are frozen in the
    phantom and wobble with the slow texture. ``attenuation_db_cm_mhz_below``
    (None: the tissue's) sets the region's attenuation; TGC still compensates the
    tissue's nominal loss, so a more attenuating layer darkens what lies below it."""

    depth_mm: float
    amplitude_mm: float = 1.0
    wavelength_x_mm: float = 40.0
    wavelength_y_mm: float = 120.0
    phase_x: float = 0.0
    phase_y: float = 0.0
    echogenicity_below: float = 1.0
    reflectivity: float = 0.1
    thickness_mm: float = 0.3
    slope_x: float = 0.0  # tilt of the sheet across the image (dz/dx)
    scatterer_density_below: float = 1.0
    striation_below: float = 0.0
    striation_period_mm: float = 1.0
    striation_angle_deg: float = 0.0
    attenuation_db_cm_mhz_below: float | None = None  # None: the tissue's (TissueParams)

    def height_mm(self, x_mm: ArrayLike, y_mm: ArrayLike) -> np.ndarray:
        x = np.asarray(x_mm, float)
        y = np.asarray(y_mm, float)
        return (
            -self.depth_mm
            + self.slope_x * x
            + self.amplitude_mm
            * np.sin(2 * np.pi * x / self.wavelength_x_mm + self.phase_x)
            * np.cos(2 * np.pi * y / self.wavelength_y_mm + self.phase_y)
        )


def random_layers(rng: np.random.Generator, max_depth_mm: float = 40.0) -> tuple:
    """In-vivo-like layering (skin, fat, muscle bellies separated by fascia):
    dark, uneven regions and bright curvilinear lines, as in real neck or arm scans."""
    n = int(rng.integers(3, 8))
    depths = np.sort(rng.uniform(1.5, max_depth_mm, n + 2))
    keep = [depths[0]]
    for d in depths[1:]:
        if d - keep[-1] > 4.0:
            keep.append(d)
    return tuple(
        Layer(
            depth_mm=float(d),
            amplitude_mm=float(rng.uniform(0.3, 2.5)),
            wavelength_x_mm=float(rng.uniform(15, 60)),
            slope_x=float(rng.uniform(-0.12, 0.12)),
            wavelength_y_mm=float(rng.uniform(40, 200)),
            phase_x=float(rng.uniform(0, 2 * np.pi)),
            phase_y=float(rng.uniform(0, 2 * np.pi)),
            echogenicity_below=float(np.exp(rng.uniform(np.log(0.08), np.log(0.9)))),
            reflectivity=float(rng.uniform(0.03, 0.2)),
            thickness_mm=float(rng.uniform(0.2, 0.6)),
        )
        for d in keep
    )


@dataclass(frozen=True)
class Phantom:
    """Surface + tissue + vessels + reflectors, with a seed that freezes the speckle."""

    vessels: tuple[Vessel, ...] = ()
    surface: Surface = field(default_factory=FlatSurface)
    tissue: TissueParams = field(default_factory=TissueParams)
    reflectors: tuple[Reflector, ...] = ()
    seed: int = 0
    half_size_mm: tuple = (60.0, 150.0)  # |x|, |y| extent of the gel block
    bottom_mm: float = -70.0  # the block's floor
    layers: tuple = ()  # Layer interfaces (in-vivo-like scenes); empty for a gel phantom

    @classmethod
    def paper(
        cls, radius_mm: float = 7.5, depth_mm: float = 18.0, length_mm: float = 200.0, seed: int = 0, **kw: Any
    ) -> Phantom:
        """One straight vessel along y at ``depth_mm`` below the flat surface."""
        v = Vessel.straight((0.0, -length_mm / 2, -depth_mm), (0.0, length_mm / 2, -depth_mm), radius_mm, name="target")
        return cls(vessels=(v,), seed=seed, **kw)

    @property
    def targets(self) -> tuple:
        return tuple(v for v in self.vessels if v.is_target)

    def surface_height_mm(self, x_mm: ArrayLike, y_mm: ArrayLike) -> np.ndarray:
        return self.surface.height_mm(x_mm, y_mm)


def _tup(a: np.ndarray) -> tuple:
    return tuple(tuple(float(x) for x in row) for row in np.asarray(a))


# -- in-vivo scenes -------------------------------------------------------------------------------


def neck_layers(rng: np.random.Generator, max_depth_mm: float, vessel_top_mm: float) -> tuple:
    """Transverse neck over the carotid: a bright skin line, subcutaneous fat, then hypoechoic muscle
    bellies (platysma, sternocleidomastoid, strap muscles) between wavy, crossing fascia above the
    vessels, and deeper muscle below them. Muscles are darker than fat and striated (perimysium);
    fat is grainy (sparse scatterers); fascia are the brightest lines."""
    layers = [
        Layer(  # skin / dermis line
            depth_mm=float(rng.uniform(0.6, 1.8)),
            amplitude_mm=float(rng.uniform(0.0, 0.4)),
            wavelength_x_mm=float(rng.uniform(30, 80)),
            echogenicity_below=float(rng.uniform(0.25, 0.9)),  # subcutaneous fat
            reflectivity=float(rng.uniform(0.12, 0.3)),
            thickness_mm=float(rng.uniform(0.3, 0.7)),
            phase_x=float(rng.uniform(0, 2 * np.pi)),
            scatterer_density_below=float(rng.uniform(0.15, 0.6)),
        )
    ]
    depth = layers[0].depth_mm
    n_above = int(rng.integers(2, 6))
    while len(layers) < 1 + n_above and depth < vessel_top_mm - 1.5:
        depth += float(rng.uniform(1.5, 5.0))
        layers.append(_fascia(rng, min(depth, vessel_top_mm - 1.0), amplitude=(0.5, 3.5), echo=(0.05, 0.45)))
    depth = max(depth, vessel_top_mm) + float(rng.uniform(4.0, 12.0))
    while depth < max_depth_mm:  # prevertebral muscles and fascia below the vessels
        layers.append(_fascia(rng, depth, amplitude=(0.3, 2.0), echo=(0.05, 0.6)))
        depth += float(rng.uniform(4.0, 12.0))
    return tuple(layers)


def fat_lobules(rng: np.random.Generator, layers: tuple) -> tuple:
    """``neck_layers`` with the subcutaneous fat as real necks often show it: dark lobules (2-12 % of the gel's
    echogenicity) between 1-3 thin, wavy septa that cross. Without them the fat is a grey band and no dark region
    near the skin is ever a non-vessel, while some zero-shot nets mark the dark fat of real frames as vessels."""
    skin, rest = layers[0], layers[1:]
    top = skin.depth_mm + skin.thickness_mm
    bottom = max(rest[0].depth_mm if rest else top + 4.0, top + 1.0)
    dark = float(np.exp(rng.uniform(np.log(0.02), np.log(0.12))))
    septa = tuple(
        Layer(
            depth_mm=float(rng.uniform(top + 0.3, bottom - 0.3)),
            amplitude_mm=float(rng.uniform(0.3, 1.5)),
            wavelength_x_mm=float(rng.uniform(6.0, 20.0)),
            wavelength_y_mm=float(rng.uniform(20.0, 80.0)),
            phase_x=float(rng.uniform(0, 2 * np.pi)),
            phase_y=float(rng.uniform(0, 2 * np.pi)),
            echogenicity_below=dark * float(np.exp(rng.uniform(-0.4, 0.4))),
            reflectivity=float(rng.uniform(0.04, 0.15)),
            thickness_mm=float(rng.uniform(0.1, 0.3)),
            scatterer_density_below=skin.scatterer_density_below,
        )
        for _ in range(int(rng.integers(1, 4)))
    )
    return (replace(skin, echogenicity_below=dark), *septa, *rest)


def _fascia(rng: np.random.Generator, depth_mm: float, amplitude: tuple, echo: tuple) -> Layer:
    return Layer(
        depth_mm=float(depth_mm),
        amplitude_mm=float(rng.uniform(*amplitude)),
        wavelength_x_mm=float(rng.uniform(12, 50)),
        wavelength_y_mm=float(rng.uniform(40, 200)),
        phase_x=float(rng.uniform(0, 2 * np.pi)),
        phase_y=float(rng.uniform(0, 2 * np.pi)),
        slope_x=float(rng.uniform(-0.2, 0.2)),
        echogenicity_below=float(np.exp(rng.uniform(np.log(echo[0]), np.log(echo[1])))),
        reflectivity=float(rng.uniform(0.03, 0.2)),
        thickness_mm=float(rng.uniform(0.2, 0.55)),
        scatterer_density_below=float(rng.uniform(0.5, 1.0)),
        striation_below=float(rng.uniform(0.0, 2.5)),  # muscle: perimysium bands
        striation_period_mm=float(rng.uniform(0.6, 2.0)),
        striation_angle_deg=float(rng.uniform(-25.0, 25.0)),
    )


def region_echogenicity(layers: tuple, x_mm: float, y_mm: float, z_mm: float) -> float:
    """Echogenicity (relative to the gel) of the tissue region holding a point: the region below the last listed
    layer whose sheet lies above it, as the renderer assigns regions; the gel's 1.0 above every layer."""
    echo = 1.0
    for lay in layers:
        if z_mm < float(lay.height_mm(x_mm, y_mm)):
            echo = lay.echogenicity_below
    return echo


WALL_IN_TISSUE = {"target": (0.5, 3.0), "jugular": (0.5, 2.0)}  # wall / tissue echogenicity, by vessel name
WALL_IN_TISSUE_OTHER = (0.7, 3.0)  # small vessels


def walls_in_their_tissue(
    rng: np.random.Generator, vessels: tuple, layers: tuple, ratio: tuple[float, float] | None = None
) -> tuple:
    """Vessels whose diffuse wall is 0.5-3x as echogenic as the tissue around them instead of 1-3x the gel's
    (``ratio``: LO-HI for every vessel instead of WALL_IN_TISSUE's ranges by vessel).

    In vivo a carotid in dark muscle is often ringless: only its specular top and bottom walls show, and the
    lumen is barely darker than the tissue beside it (real recording 0024). Walls drawn relative to the gel are
    bright rings in every simulated neck (muscle is 0.05-0.45), so a net learns "dark blob in a bright ring"."""
    out = []
    for v in vessels:
        x, y, z = v.points[len(v.points) // 2]
        lo, hi = ratio or WALL_IN_TISSUE.get(v.name, WALL_IN_TISSUE_OTHER)
        factor = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
        out.append(replace(v, wall_echogenicity=factor * region_echogenicity(layers, x, y, z)))
    return tuple(out)


def neck_vessels(
    rng: np.random.Generator, carotid: Vessel, max_depth_mm: float, length_mm: float, jugular_rate: float = 0.85
) -> tuple:
    """Non-target vessels of a transverse neck view beside ``carotid``: usually the internal jugular vein
    (lateral and a little superficial, larger, thin-walled and compressible: flattened to an oval by the
    probe, sometimes almost closed) and 0-2 small veins or arteries (thyroid, external jugular)."""
    c = carotid.points[0]
    rc = float(carotid.radii.mean())
    out = []
    side = float(rng.choice([-1.0, 1.0]))
    if rng.uniform() < jugular_rate:
        rj = float(np.clip(rc * rng.uniform(1.0, 1.9), 2.5, 9.0))
        # clear of the carotid even when the probe flattens it (lateral bulge up to +35 %)
        dx = side * (rc + 1.35 * rj + rng.uniform(1.0, 5.0))
        zj = float(np.clip(c[2] + rng.uniform(-0.5, 1.0) * rc, -(max_depth_mm - rj - 2.0), -(rj * 0.4 + 2.0)))
        out.append(
            Vessel.straight(
                (c[0] + dx, c[1], zj),
                (c[0] + dx, c[1] + length_mm, zj),
                rj,
                name="jugular",
                is_target=False,
                compliance=float(rng.uniform(4.0, 20.0)),
                wall_thickness_mm=float(rng.uniform(0.15, 0.4)),
                wall_echogenicity=float(rng.uniform(0.8, 1.8)),
                wall_reflectivity=float(rng.uniform(0.02, 0.1)),
            )
        )
    for _ in range(int(rng.integers(0, 3))):
        rs = float(rng.uniform(0.7, 2.2))
        x = c[0] + float(rng.uniform(-18, 18))
        z = -float(rng.uniform(rs + 2.0, max(rs + 2.5, -c[2] + rc + 6.0)))
        if abs(x - c[0]) < rc + rs + 1.5 and abs(z - c[2]) < rc + rs + 1.5:
            continue  # would overlap the carotid
        out.append(
            Vessel.straight(
                (x, c[1], z),
                (x + float(rng.uniform(-5, 5)), c[1] + length_mm, z),
                rs,
                name=f"small{len(out)}",
                is_target=False,
                compliance=float(rng.uniform(1.0, 6.0)),
                wall_thickness_mm=float(rng.uniform(0.15, 0.5)),
                wall_echogenicity=float(rng.uniform(1.0, 3.0)),
                wall_reflectivity=float(rng.uniform(0.03, 0.15)),
            )
        )
    return tuple(out)
