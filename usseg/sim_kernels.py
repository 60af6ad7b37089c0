"""Numba kernels of the B-mode simulator and the structures they read.

Every kernel takes NamedTuples (numba passes them as typed tuples): the field
names are the contract between ``usseg.simulator`` and the kernels, not the
argument order. Numba 0.6x drops writes to a tuple's arrays made directly in a
``prange`` body or in a function inlined into it, so the per-row functions that
write through a tuple are ordinary (not inlined) jitted functions. Lengths in mm unless a name says px. The kernels are split by
stage (scatter field, point-spread function, attenuation, echo power, masks) so
each can be run and tested on its own; ``usseg.simulator.Simulator`` builds the
structures and calls them in order.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

MAX_VESSELS = 8
NOISE_TABLE = 509  # electronic noise: windows of one fixed complex Gaussian table (prime size)
FLUID_ALPHA_DB_CM_MHZ = 0.002  # water / blood-mimicking fluid barely attenuates
_PHI_N = 97  # standard normal CDF table on [-4, 4] (linear interpolation: error < 1e-3)
_PHI = np.array([0.5 * (1.0 + math.erf(x / math.sqrt(2.0))) for x in np.linspace(-4.0, 4.0, _PHI_N)])
_GAUSS = np.exp(-0.5 * np.linspace(-4.0, 4.0, _PHI_N) ** 2)  # same grid


class Grid(NamedTuple):
    """The image plane: probe pose in the phantom frame and the pixel grid."""

    rot: np.ndarray  # (3, 3) probe axes in the phantom frame (columns: lateral x_p, elevation y_p, beam z_p)
    origin_mm: np.ndarray  # (3,) probe face centre in the phantom frame
    width_px: int
    height_px: int
    dx_mm: float
    dz_mm: float
    x0_mm: float  # lateral position of column 0's centre
    z0_mm: float  # depth of row 0's centre (displayed, i.e. deformed, depth)


class Indentation(NamedTuple):
    """Probe indentation: tissue above ``decay_depth_mm`` is compressed."""

    col_mm: np.ndarray  # (W,) indentation of the probe face per column (> 0 presses in)
    decay_depth_mm: float
    enabled: bool


class Vessels(NamedTuple):
    """Centreline segments near the image plane and the vessels' cross-sections (arrays of MAX_VESSELS)."""

    n_vessels: int
    seg_a: np.ndarray  # (S, 3) segment start
    seg_d: np.ndarray  # (S, 3) segment vector
    seg_il2: np.ndarray  # (S,) 1 / |seg_d|^2
    seg_n1: np.ndarray  # (S, 3) vertical semi-axis: probe z made perpendicular to the segment
    seg_r0: np.ndarray  # (S,) lumen radius at the start
    seg_r1: np.ndarray  # (S,) at the end
    seg_sin_el: (
        np.ndarray
    )  # (S,) |probe elevation axis perpendicular to the segment|: 0 when it crosses the plane square
    seg_lo: np.ndarray  # (V,) first segment of each vessel
    seg_hi: np.ndarray  # (V,) one past its last segment
    flat: np.ndarray  # (V,) vertical flattening under probe pressure (0: round)
    widen: np.ndarray  # (V,) lateral widening that goes with it
    wall_ratio: np.ndarray  # (V,) wall thickness / mean radius
    wall_echo: np.ndarray  # (V,) diffuse wall backscatter amplitude relative to the tissue
    wall_refl: np.ndarray  # (V,) specular amplitude reflection of the wall interfaces
    wall_spec_n: np.ndarray  # (V,) its fall with the angle to the beam: |cos|^n
    box: np.ndarray  # (V, 4) int64 pixel bounding box u0, u1, v0, v1 (empty when u0 > u1)
    max_radius_mm: np.ndarray  # (V,) largest lumen radius


class Bubbles(NamedTuple):
    """Air bubbles the image plane cuts: bright top, black inside, shadow below."""

    center_mm: np.ndarray  # (B, 3)
    radius_mm: np.ndarray  # (B,)
    reflectivity: np.ndarray  # (B,)


class Block(NamedTuple):
    """The gel block (or limb) the probe sits on."""

    cylinder: bool  # cylindrical (arm-like) surface with its axis along y, else flat at z = 0
    radius_mm: float
    bottom_mm: float
    half_x_mm: float
    half_y_mm: float


class Regions(NamedTuple):
    """Tissue regions between layer interfaces and their texture, as data (region 0 lies
    above the first interface; region k + 1 below interface k)."""

    rows: np.ndarray  # (L, W) display row of each interface per column
    cos: np.ndarray  # (L, W) cosine between the interface normal and the beam
    reflectivity: np.ndarray  # (L,) specular reflection of each interface (fascia)
    thickness_px: np.ndarray  # (L,) half-thickness of its bright line (rows)
    echo: np.ndarray  # (L + 1,) amplitude echogenicity per region
    density: np.ndarray  # (L + 1,) fraction of scatterer cells occupied (1: fully developed speckle)
    striation: np.ndarray  # (L + 1,) strength of the striation bands (0: none)
    striation_inv_period: np.ndarray  # (L + 1,) 1 / band period (1/mm)
    striation_normal: np.ndarray  # (L + 1, 3) normal of the band planes in the phantom frame
    all_dense: bool  # every region has density 1 (the speckle kernel's fast path)
    any_striation: bool  # some region has striation bands
    alpha_db_cm_mhz: np.ndarray  # (L + 1,) attenuation per region


class Texture(NamedTuple):
    """Scatterer field, slice profile and the sub-pixel edge spread of one frame."""

    seed: int
    lattice_mm: float  # scatterer cell size
    floc_cell_mm: float  # lattice of the pulp flocs
    floc_p: float  # chance that a floc cell holds a floc
    floc_gain: float  # amplitude of a floc relative to the diffuse speckle
    lumen_echo: float  # fluid clutter amplitude relative to the tissue
    alpha_tissue: float  # dB/cm/MHz
    lowfreq: np.ndarray  # (H, W) slowly varying echogenicity (pulp density)
    el_step_mm: float  # spacing of the world-anchored elevation samples
    el_offset0_mm: float  # offset of sample 0 from the image plane (same for every pixel)
    el_weights: np.ndarray  # (H, n_el) slice-profile weights per row, unit energy
    edge_sigma_x_mm: np.ndarray  # (H,) lateral edge spread the pixel grid cannot resolve, per row
    edge_sigma_z_mm: float  # axial edge spread the pixel grid cannot resolve


class Switches(NamedTuple):
    speckle: bool
    specular: bool
    shadowing: bool
    texture: bool
    enhancement: bool


class RowPoints(NamedTuple):
    """One image row's phantom-frame pixel points (undeformed tissue), whether each lies in the block and
    which tissue region holds it: filled by ``_row_points``, read by the other row stages."""

    qx: np.ndarray
    qy: np.ndarray
    qz: np.ndarray
    inside: np.ndarray
    region: np.ndarray


class ScatterField(NamedTuple):
    """Output of the scatter stage (before the PSF)."""

    re: np.ndarray  # (H, W) float32 complex scatter amplitude, real part (specular lines included)
    im: np.ndarray  # (H, W) float32 imaginary part
    alpha: np.ndarray  # (H, W) float32 local attenuation (dB/cm/MHz; 0 outside the tissue)
    loss: np.ndarray  # (H, W) float32 transmission loss of bubbles, grazing walls and fascia (dB/2 per row)
    rho: np.ndarray  # (V, H, W) float32 normalised lumen radius per vessel (< 1 inside; 1e3 far away)
    inside: np.ndarray  # (H, W) uint8 pixel lies in the tissue


# ---------------------------------------------------------------------------------
# hashing


@njit(inline="always")
def _mix(h: np.uint64):
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xFF51AFD7ED558CCD)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xC4CEB9FE1A85EC53)
    h ^= h >> np.uint64(33)
    return h


@njit(inline="always")
def hash3(ix: int, iy: int, iz: int, seed: int) -> np.uint64:
    """Well-mixed 64-bit hash of a lattice cell (flocs, value noise)."""
    h = (
        np.uint64(ix) * np.uint64(0x9E3779B97F4A7C15)
        + np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F)
        + np.uint64(iz) * np.uint64(0x165667B19E3779F9)
        + np.uint64(seed) * np.uint64(0x27D4EB2F165667C5)
    )
    return _mix(h)


@njit(inline="always")
def _hash3_fast(ix: int, iy: int, iz: int, seedmix: np.uint64):
    """Cheaper hash for the speckle field (one multiply in the finaliser; vectorises)."""
    h = (
        (np.uint64(ix) * np.uint64(0x9E3779B97F4A7C15))
        ^ (np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F))
        ^ (np.uint64(iz) * np.uint64(0x165667B19E3779F9))
        ^ seedmix
    )
    h ^= h >> np.uint64(32)
    h *= np.uint64(0xD6E8FEB86659FD93)
    h ^= h >> np.uint64(29)
    return h


@njit(inline="always")
def _phi(x: float):
    """Standard normal CDF (table lookup)."""
    p = (x + 4.0) * ((_PHI_N - 1) / 8.0)
    if p <= 0.0:
        return 0.0
    if p >= _PHI_N - 1:
        return 1.0
    i = int(p)
    f = p - i
    return _PHI[i] + f * (_PHI[i + 1] - _PHI[i])


@njit(fastmath=True, cache=True)
def value_noise(px: np.ndarray, py: np.ndarray, pz: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth 3-D value noise in [-1, 1] (trilinear over a hashed lattice)."""
    n = px.shape[0]
    out = np.empty(n)
    inv = 1.0 / cell
    for i in range(n):
        x = px[i] * inv
        y = py[i] * inv
        z = pz[i] * inv
        ix = math.floor(x)
        iy = math.floor(y)
        iz = math.floor(z)
        fx = x - ix
        fy = y - iy
        fz = z - iz
        fx = fx * fx * (3 - 2 * fx)
        fy = fy * fy * (3 - 2 * fy)
        fz = fz * fz * (3 - 2 * fz)
        acc = 0.0
        for cx in range(2):
            wx = fx if cx else 1 - fx
            for cy in range(2):
                wy = fy if cy else 1 - fy
                for cz in range(2):
                    wz = fz if cz else 1 - fz
                    h = hash3(np.int64(ix + cx), np.int64(iy + cy), np.int64(iz + cz), seed)
                    acc += wx * wy * wz * ((h & np.uint64(0xFFFFFF)) / 16777216.0 * 2.0 - 1.0)
        out[i] = acc
    return out


@njit(fastmath=True, cache=True)
def pulp_noise(q: np.ndarray, scale_mm: float, seed: int) -> np.ndarray:
    """Slow pulp-density variation at points q (N, 3): two octaves of value noise."""
    return 0.8 * value_noise(q[:, 0], q[:, 1], q[:, 2], scale_mm, seed + 3) + 0.45 * value_noise(
        q[:, 0], q[:, 1], q[:, 2], scale_mm / 2.5, seed + 5
    )


# ---------------------------------------------------------------------------------
# geometry


@njit(inline="always")
def _undeformed_depth(zpd: float, delta: float, decay_mm: float, enabled: bool):
    """Probe-frame depth in the undeformed tissue of a displayed depth ``zpd``."""
    push = delta if delta > 0.0 else 0.0
    if enabled and delta > 0.0 and zpd < decay_mm - delta:
        D = zpd / (1.0 - delta / decay_mm)
    else:
        D = zpd + push
    return D - push


@njit(inline="always")
def _seg_foot(qx: float, qy: float, qz: float, s: int, sa: np.ndarray, sd: np.ndarray, il2: np.ndarray):
    """Position t along segment s of the foot of q, the offset o = q - foot and
    |o|^2. (Per-pixel helpers take arrays, not the structures: passing a
    NamedTuple into an inlined function updates the reference count of every
    array it holds.)"""
    dx = sd[s, 0]
    dy = sd[s, 1]
    dz = sd[s, 2]
    t = ((qx - sa[s, 0]) * dx + (qy - sa[s, 1]) * dy + (qz - sa[s, 2]) * dz) * il2[s]
    if t < 0.0:
        t = 0.0
    elif t > 1.0:
        t = 1.0
    ox = qx - (sa[s, 0] + t * dx)
    oy = qy - (sa[s, 1] + t * dy)
    oz = qz - (sa[s, 2] + t * dz)
    return t, ox, oy, oz, ox * ox + oy * oy + oz * oz


# Closest segment of a vessel's centreline to a point: the cross-section radius is
# the one at the foot point, so a radius that changes along the vessel, an
# aneurysm, is rendered circle by circle. Neighbouring pixels share their closest
# segment: the foot on the previous pixel's segment (``hint``) is kept when it falls
# inside that segment (a local minimum); otherwise _walk_segments moves along the
# polyline, or _scan_segments scans all segments when there is no hint. Comparing
# rho instead of the distance would stop at false minima where the radius changes.
# The callers spell the common path out: as an inlined helper returning the tuple it
# ran 6x slower (numba 0.68).


@njit(fastmath=True, cache=True)
def _scan_segments(qx: float, qy: float, qz: float, lo: int, hi: int, sa: np.ndarray, sd: np.ndarray, il2: np.ndarray):
    if hi <= lo:
        return -1, 0.0, 0.0, 0.0, 0.0, 1e30
    best_s = lo
    best = 1e30
    for s in range(lo, hi):
        d2 = _seg_foot(qx, qy, qz, s, sa, sd, il2)[4]
        if d2 < best:
            best = d2
            best_s = s
    t, ox, oy, oz, d2 = _seg_foot(qx, qy, qz, best_s, sa, sd, il2)
    return best_s, t, ox, oy, oz, d2


@njit(fastmath=True, cache=True)
def _walk_segments(
    qx: float, qy: float, qz: float, s: int, lo: int, hi: int, sa: np.ndarray, sd: np.ndarray, il2: np.ndarray
):
    """From segment s whose foot is clamped at an end, move to the neighbour while
    the distance shrinks (only a clamped end can hand over)."""
    t, ox, oy, oz, d2 = _seg_foot(qx, qy, qz, s, sa, sd, il2)
    step = -1 if t <= 0.0 else 1
    while lo <= s + step < hi:
        t2, ox2, oy2, oz2, e2 = _seg_foot(qx, qy, qz, s + step, sa, sd, il2)
        if e2 >= d2:
            break
        s += step
        t, ox, oy, oz, d2 = t2, ox2, oy2, oz2, e2
        if not ((step < 0 and t <= 0.0) or (step > 0 and t >= 1.0)):
            break
    return s, t, ox, oy, oz, d2


@njit(inline="always")
def lumen_rho(
    s: int,
    t: float,
    ox: float,
    oy: float,
    oz: float,
    d2: float,
    n1: np.ndarray,
    r0: np.ndarray,
    r1: np.ndarray,
    flat: float,
    widen: float,
) -> tuple[float, float, float, float, float]:
    """Normalised elliptic radius (1 on the lumen boundary; vertical semi-axis
    along n1 = probe z made perpendicular to the centreline, flattened by
    ``flat``, widened by ``widen``), the local radius and the world gradient of rho."""
    r = r0[s] + t * (r1[s] - r0[s])
    n1x = n1[s, 0]
    n1y = n1[s, 1]
    n1z = n1[s, 2]
    ov = ox * n1x + oy * n1y + oz * n1z
    oh2 = d2 - ov * ov
    if oh2 < 0.0:
        oh2 = 0.0
    ia2 = 1.0 / (r * (1.0 - flat)) ** 2
    ib2 = 1.0 / (r * (1.0 + widen)) ** 2
    rho = math.sqrt(ov * ov * ia2 + oh2 * ib2)
    # grad(rho^2) / 2 = ov / a^2 n1 + (o - ov n1) / b^2, so grad(rho) = that / rho
    irho = 1.0 / max(rho, 1e-9)
    cv = ov * (ia2 - ib2)
    gx = (cv * n1x + ox * ib2) * irho
    gy = (cv * n1y + oy * ib2) * irho
    gz = (cv * n1z + oz * ib2) * irho
    return rho, r, gx, gy, gz


@njit(fastmath=True, cache=True)
def _row_points(
    grid: Grid,
    dent: Indentation,
    block: Block,
    reg: Regions,
    v: int,
    pts: RowPoints,
):
    """Phantom-frame point of every pixel of row v (undeformed tissue), whether it
    lies in the block and which tissue region holds it."""
    qx, qy, qz, inside, region = pts.qx, pts.qy, pts.qz, pts.inside, pts.region
    R = grid.rot
    t = grid.origin_mm
    col = dent.col_mm
    decay = dent.decay_depth_mm
    enabled = dent.enabled
    rows = reg.rows
    x0 = grid.x0_mm
    dx = grid.dx_mm
    zpd = grid.z0_mm + v * grid.dz_mm
    cyl = block.cylinder
    rad = block.radius_mm
    bottom = block.bottom_mm
    hx = block.half_x_mm
    hy = block.half_y_mm
    for u in range(grid.width_px):
        xp = x0 + u * dx
        zu = _undeformed_depth(zpd, col[u], decay, enabled)
        x = R[0, 0] * xp + R[0, 2] * zu + t[0]
        y = R[1, 0] * xp + R[1, 2] * zu + t[1]
        z = R[2, 0] * xp + R[2, 2] * zu + t[2]
        qx[u] = x
        qy[u] = y
        qz[u] = z
        top = 0.0
        if cyl:
            rr = rad * rad - x * x
            top = (math.sqrt(rr) - rad) if rr > 0.0 else -1e9
        inside[u] = (z <= top + 1e-6) and (z > bottom) and (abs(x) < hx) and (abs(y) < hy)
        k = 0
        for i in range(rows.shape[0]):
            if v > rows[i, u]:
                k = i + 1
        region[u] = k


@njit(fastmath=True, cache=True)
def _row_speckle(
    grid: Grid,
    tex: Texture,
    reg: Regions,
    seedmix: np.uint64,
    pts: RowPoints,
    wrow: np.ndarray,
    wk: np.ndarray,
    sre: np.ndarray,
    sim: np.ndarray,
):
    """Speckle of every pixel of a row: the complex scatterers of its elevation
    samples, weighted by the slice profile ``wrow`` and by each sample's amplitude
    ``wk`` [sample, u], summed into ``sre``, ``sim``. The scatterers are a hashed
    lattice frozen in the phantom, sampled at world-anchored positions along the
    elevation axis (moving the probe out of plane re-weights the same scatterers);
    each part is a sum of two 14-bit uniforms (zero mean, unit variance, close to
    Gaussian after the slice and PSF sums). A cell is empty with probability
    1 - density of its region (sparse scatterers: pre-Rayleigh speckle), the others
    scaled to keep the mean intensity."""
    qx, qy, qz, region = pts.qx, pts.qy, pts.qz, pts.region
    ex = grid.rot[0, 1]
    ey = grid.rot[1, 1]
    ez = grid.rot[2, 1]
    inv = 1.0 / tex.lattice_mm
    o0 = tex.el_offset0_mm
    step = tex.el_step_mm
    scale = math.sqrt(6.0) / 16384.0  # var of a sum of two uniforms on [0, 2^14): 2 * 2^28 / 12
    W = grid.width_px
    m14 = np.uint64(0x3FFF)
    dense = reg.all_dense
    thr = np.empty(W if not dense else 1, np.int64)
    gain = np.empty(W if not dense else 1)
    if not dense:
        density = reg.density
        for u in range(W):
            p = density[region[u]]
            thr[u] = np.int64(p * 256.0)
            gain[u] = 1.0 / math.sqrt(max(p, 1e-3))
    for u in range(W):
        sre[u] = 0.0
        sim[u] = 0.0
    for j in range(wk.shape[0]):
        o = o0 + j * step
        w = wrow[j] * scale
        for u in range(W):
            # quarter-cell offset: world-anchored samples (multiples of the 0.3 mm step, 2.5 cells) never
            # sit on a cell edge, where rounding would flip them between cells
            px = (qx[u] + o * ex) * inv + 0.25
            py = (qy[u] + o * ey) * inv + 0.25
            pz = (qz[u] + o * ez) * inv + 0.25
            h = _hash3_fast(np.int64(math.floor(px)), np.int64(math.floor(py)), np.int64(math.floor(pz)), seedmix)
            a = np.int64(h & m14) + np.int64((h >> np.uint64(14)) & m14) - 16383
            b = np.int64((h >> np.uint64(28)) & m14) + np.int64((h >> np.uint64(42)) & m14) - 16383
            g = w * wk[j, u]
            if not dense:
                g = g * gain[u] if np.int64(h >> np.uint64(56)) < thr[u] else 0.0
            sre[u] += g * np.float64(a)
            sim[u] += g * np.float64(b)


@njit(inline="always")
def _floc_gain(qx: float, qy: float, qz: float, cell: float, p: float, gain: float, seed: int, last: np.ndarray):
    """Sparse bright round clumps of pulp (flocs) frozen in the phantom. ``last``
    caches the previous pixel's floc cell (index, has-a-floc, floc centre):
    neighbouring pixels share cells, so the cell is hashed once."""
    inv = 1.0 / cell
    cx = math.floor(qx * inv)
    cy = math.floor(qy * inv)
    cz = math.floor(qz * inv)
    if not (cx == last[0] and cy == last[1] and cz == last[2]):
        last[0] = cx
        last[1] = cy
        last[2] = cz
        hc = hash3(np.int64(cx), np.int64(cy), np.int64(cz), seed + 7)
        last[3] = 1.0 if (hc & np.uint64(0xFFFF)) < np.uint64(p * 65536.0) else 0.0
        last[4] = (cx + 0.25 + 0.5 * (((hc >> np.uint64(16)) & np.uint64(0xFF)) / 256.0)) * cell
        last[5] = (cy + 0.25 + 0.5 * (((hc >> np.uint64(24)) & np.uint64(0xFF)) / 256.0)) * cell
        last[6] = (cz + 0.25 + 0.5 * (((hc >> np.uint64(32)) & np.uint64(0xFF)) / 256.0)) * cell
    if last[3] == 0.0:
        return 1.0
    px = last[4] - qx
    py = last[5] - qy
    pz = last[6] - qz
    if px * px + py * py + pz * pz < (0.4 * cell) ** 2:
        return gain
    return 1.0


@njit(inline="always")
def _striation_gain(
    qx: float, qy: float, qz: float, strength: float, inv_period: float, nx: float, ny: float, nz: float, lf: float
):
    """Bright bands of a fibrous region (muscle septa): planes with normal n frozen
    in the phantom, wobbling with the slow texture. Triangular profile a quarter
    period wide (mean amplitude kept)."""
    phase = (qx * nx + qy * ny + qz * nz) * inv_period + 3.0 * (lf - 1.0)
    fr = phase - math.floor(phase)
    band = 1.0 - abs(fr - 0.5) * 4.0
    if band < 0.0:
        band = 0.0
    return max(1.0 + strength * (band - 0.25), 0.05)


@njit(fastmath=True, cache=True)
def _row_tissue(
    grid: Grid,
    reg: Regions,
    tex: Texture,
    sw: Switches,
    v: int,
    pts: RowPoints,
    amp: np.ndarray,
    spec: np.ndarray,
    loss: np.ndarray,
    last: np.ndarray,
):
    """Tissue amplitude (region echogenicity, slow pulp variation, striation,
    flocs) and the fascia lines' specular echo and transmission loss, per pixel."""
    qx, qy, qz, inside, region = pts.qx, pts.qy, pts.qz, pts.inside, pts.region
    lowfreq = tex.lowfreq
    echo = reg.echo
    stri = reg.striation
    inv_per = reg.striation_inv_period
    nrm = reg.striation_normal
    rows = reg.rows
    cosf = reg.cos
    refl = reg.reflectivity
    thick = reg.thickness_px
    cell = tex.floc_cell_mm
    fp = tex.floc_p
    fg = tex.floc_gain
    seed = tex.seed
    W = grid.width_px
    tex_on = sw.texture
    for u in range(W):  # separate simple loops: they vectorise
        spec[u] = 0.0
        loss[u] = 0.0
        lf = lowfreq[v, u] if tex_on else np.float32(1.0)
        amp[u] = lf * echo[region[u]] if inside[u] else 0.0
    if tex_on and reg.any_striation:
        for u in range(W):
            k = region[u]
            if stri[k] > 0.0 and inside[u]:
                g = _striation_gain(
                    qx[u], qy[u], qz[u], stri[k], inv_per[k], nrm[k, 0], nrm[k, 1], nrm[k, 2], lowfreq[v, u]
                )
                amp[u] *= g
    if tex_on and fp > 0.0:
        last[:7] = -1e300  # floc cache: no cell yet (not NaN: fastmath assumes no NaNs)
        for u in range(W):
            if inside[u]:
                amp[u] *= _floc_gain(qx[u], qy[u], qz[u], cell, fp, fg, seed, last)
    for i in range(rows.shape[0]):  # bright fascia lines at the region interfaces
        for u in range(W):
            d = abs(v - rows[i, u])
            if d < thick[i] and inside[u]:
                wl = 1.0 - d / thick[i]
                lf = lowfreq[v, u] if tex_on else 1.0
                if sw.specular:  # brightness varies along the fascia
                    spec[u] += refl[i] * cosf[i, u] ** 4 * wl * 120.0 * lf**6
                if sw.shadowing:
                    loss[u] += 0.5 * wl


@njit(inline="always")
def _line_weight(x: float, inv_s_mm: float, dz: float):
    """Profile across a specular interface at x = distance / spread (the unresolved
    PSF, spread s), integral one row: a Gaussian (table lookup)."""
    p = (x + 4.0) * ((_PHI_N - 1) / 8.0)
    if p <= 0.0 or p >= _PHI_N - 1:
        return 0.0
    i = int(p)
    f = p - i
    return (_GAUSS[i] + f * (_GAUSS[i + 1] - _GAUSS[i])) * dz * inv_s_mm * 0.39894228


@njit(inline="always")
def _mix_vessel(
    d1: float,
    d2: float,
    de: float,
    sb: float,
    o0: float,
    step: float,
    wall2: float,
    lum2: float,
    wrow: np.ndarray,
    a: np.ndarray,
):
    """Partial volume of lumen and wall per elevation sample: the tissue, wall and
    lumen intensities weighted by the fraction of the unresolved PSF on each side
    of the two boundaries (signed in-plane distances d1, d2; de: their change per
    mm of elevation). Updates the sample amplitudes ``a``; returns the slice-
    weighted fluid fraction."""
    isb = 1.0 / sb
    if abs(de) * (abs(o0) + a.shape[0] * step) < 0.05 * sb:  # the boundary does not move across the slice
        f1 = _phi(d1 * isb)
        f2 = _phi(d2 * isb)
        for j in range(a.shape[0]):
            a[j] = math.sqrt(a[j] * a[j] * f2 + wall2 * (f1 - f2) + lum2 * (1.0 - f1))
        return 1.0 - f1
    fl = 0.0
    for j in range(a.shape[0]):
        o = o0 + j * step
        f1 = _phi((d1 + o * de) * isb)
        f2 = _phi((d2 + o * de) * isb)
        a[j] = math.sqrt(a[j] * a[j] * f2 + wall2 * (f1 - f2) + lum2 * (1.0 - f1))
        fl += (1.0 - f1) * wrow[j] * wrow[j]
    return fl


@njit(fastmath=True, cache=True)
def _row_feet(
    qx: np.ndarray,
    qy: np.ndarray,
    qz: np.ndarray,
    inside: np.ndarray,
    u0: int,
    u1: int,
    lo: int,
    hi: int,
    sa: np.ndarray,
    sd: np.ndarray,
    il2: np.ndarray,
    sin_el: np.ndarray,
    r_out: float,
    near_mm: float,
    span: float,
    dx: float,
    feet: np.ndarray,
    seg_of: np.ndarray,
    near_u: np.ndarray,
):
    """Closest segment and foot (t, offset, |offset|^2 into ``feet``) of the pixels
    u0..u1 of a row, and the list of those within reach of a vessel (returns how
    many). Farther pixels are skipped ahead: the distance to the centreline shrinks
    by at most one step per pixel (twice the lateral spacing covers the column-to-
    column change of the compression); a landing starts a full segment scan, since
    the walk from a far hint may stop early. A tight loop of its own: inside the
    shading loop it ran 3x slower."""
    n = 0
    hint = -1
    skip_to = -1
    for u in range(u0, u1 + 1):
        if not inside[u] or u < skip_to:
            continue
        x, y, z = qx[u], qy[u], qz[u]
        if lo <= hint < hi:  # closest segment (see _walk_segments)
            t, ox, oy, oz, d2 = _seg_foot(x, y, z, hint, sa, sd, il2)
            if not (0.0 < t < 1.0):
                hint, t, ox, oy, oz, d2 = _walk_segments(x, y, z, hint, lo, hi, sa, sd, il2)
        else:
            hint, t, ox, oy, oz, d2 = _scan_segments(x, y, z, lo, hi, sa, sd, il2)
        if hint < 0:
            return n
        # beyond the wall, the PSF and the elevation samples (which move the boundary only as far
        # as the slice's axis leans against the vessel)
        if d2 > (r_out + near_mm + span * sin_el[hint]) ** 2:
            n_skip = int((math.sqrt(d2) - r_out - near_mm - span) / (2.0 * dx))
            if n_skip > 1:
                skip_to = u + n_skip
                hint = -1
            continue
        seg_of[u] = hint
        feet[0, u] = t
        feet[1, u] = ox
        feet[2, u] = oy
        feet[3, u] = oz
        feet[4, u] = d2
        near_u[n] = u
        n += 1
    return n


@njit(fastmath=True, cache=True)
def _row_vessels(
    grid: Grid,
    ves: Vessels,
    tex: Texture,
    v: int,
    pts: RowPoints,
    lowfreq_on: bool,
    wk: np.ndarray,
    spec: np.ndarray,
    loss: np.ndarray,
    fluid: np.ndarray,
    in_vessel: np.ndarray,
    rho_out: np.ndarray,
    a: np.ndarray,
    feet: np.ndarray,
    seg_of: np.ndarray,
    near_u: np.ndarray,
):
    """Lumen and wall of every vessel, mixed into the elevation samples' amplitudes
    ``wk`` [sample, u]; specular lines (R |cos|^n to the beam) and grazing-edge
    loss on both wall interfaces; the normalised radius for the masks."""
    qx, qy, qz, inside = pts.qx, pts.qy, pts.qz, pts.inside
    R = grid.rot
    dz = grid.dz_mm
    sa, sd, il2, n1, r0, r1 = ves.seg_a, ves.seg_d, ves.seg_il2, ves.seg_n1, ves.seg_r0, ves.seg_r1
    lo, hi, box, sin_el = ves.seg_lo, ves.seg_hi, ves.box, ves.seg_sin_el
    lowfreq = tex.lowfreq
    wrow = tex.el_weights[v]
    o0 = tex.el_offset0_mm
    step = tex.el_step_mm
    n_el = wk.shape[0]
    span = max(abs(o0), abs(o0 + (n_el - 1) * step))  # farthest elevation sample from the plane
    sbx = tex.edge_sigma_x_mm[v]
    sbz = tex.edge_sigma_z_mm
    lum2 = tex.lumen_echo * tex.lumen_echo
    near_mm = 4.0 * max(sbx, sbz) + dz  # PSF tail and line reach; elevation samples add span * sin
    a = a[:n_el]  # scratch: the samples' amplitudes at an edge pixel
    for k in range(ves.n_vessels):
        rw = 1.0 + ves.wall_ratio[k]
        flat = ves.flat[k]
        widen = ves.widen[k]
        refl = ves.wall_refl[k]
        spec_n = ves.wall_spec_n[k]
        wecho = ves.wall_echo[k]
        lo_k = lo[k]
        hi_k = hi[k]
        r_out = ves.max_radius_mm[k] * (1.0 + widen) * rw  # outer wall, widest
        for u in range(grid.width_px):
            rho_out[k, v, u] = 1e3
        if v < box[k, 2] or v > box[k, 3]:
            continue
        n_near = _row_feet(
            qx,
            qy,
            qz,
            inside,
            box[k, 0],
            box[k, 1],
            lo_k,
            hi_k,
            sa,
            sd,
            il2,
            sin_el,
            r_out,
            near_mm,
            span,
            grid.dx_mm,
            feet,
            seg_of,
            near_u,
        )
        for i in range(n_near):
            u = near_u[i]
            hint = seg_of[u]
            t, ox, oy, oz, d2 = feet[0, u], feet[1, u], feet[2, u], feet[3, u], feet[4, u]
            far_mm = near_mm + span * sin_el[hint]
            a_in = (r0[hint] + t * (r1[hint] - r0[hint])) * (1.0 - flat)  # smallest semi-axis here
            if d2 < (a_in - far_mm) ** 2 and a_in > far_mm:  # deep in the lumen: no edge within reach
                rho_out[k, v, u] = math.sqrt(d2) / a_in
                for j in range(n_el):
                    wk[j, u] = tex.lumen_echo
                fluid[u] = 1.0
                if not in_vessel[u]:
                    spec[u] = 0.0
                    in_vessel[u] = True
                continue
            rho, r, gx, gy, gz = lumen_rho(hint, t, ox, oy, oz, d2, n1, r0, r1, flat, widen)
            rho_out[k, v, u] = rho
            gxp = gx * R[0, 0] + gy * R[1, 0] + gz * R[2, 0]
            gep = gx * R[0, 1] + gy * R[1, 1] + gz * R[2, 1]
            gzp = gx * R[0, 2] + gy * R[1, 2] + gz * R[2, 2]
            igin = 1.0 / (math.sqrt(gxp * gxp + gzp * gzp) + 1e-9)  # 1 / in-plane gradient of rho (mm)
            sb = math.sqrt((gxp * sbx) ** 2 + (gzp * sbz) ** 2) * igin  # edge spread along the normal
            d1 = (rho - 1.0) * igin  # signed in-plane distance to the lumen boundary (> 0 outside)
            d2 = (rho - rw) * igin  # to the outer wall boundary
            de = gep * igin
            reach = 4.0 * sb + abs(de) * span
            lf = lowfreq[v, u] if lowfreq_on else 1.0
            if d2 < 0.0 and not in_vessel[u]:  # no fascia inside a vessel: only its wall lines
                spec[u] = 0.0
                in_vessel[u] = True
            if d2 < -reach and d1 > reach:  # inside the wall
                for j in range(n_el):
                    wk[j, u] = wecho * lf
            elif d1 < -reach:  # inside the lumen
                for j in range(n_el):
                    wk[j, u] = tex.lumen_echo
                fluid[u] = 1.0
            elif d1 < reach or d2 < reach:  # at an edge
                for j in range(n_el):
                    a[j] = wk[j, u]
                fl = _mix_vessel(d1, d2, de, sb, o0, step, (wecho * lf) ** 2, lum2, wrow, a)
                fluid[u] = max(fluid[u], fl)
                for j in range(n_el):
                    wk[j, u] = a[j]
            if abs(d1) > 4.0 * sb and abs(d2) > 4.0 * sb:  # no interface line here
                continue
            cosb = abs(gzp) / (math.sqrt(gx * gx + gy * gy + gz * gz) + 1e-12)  # normal against the beam
            isb = 1.0 / sb
            w = _line_weight(d1 * isb, isb, dz) + _line_weight(d2 * isb, isb, dz)
            lobe = cosb**4 if spec_n == 4.0 else cosb**spec_n  # the default stays bit-identical
            spec[u] += refl * lobe * w * 120.0
            if gzp > 0.0:  # edge shadows start where the beam leaves a grazed wall: distal of the tangent points
                loss[u] += 1.5 * (1.0 - cosb) ** 4 * w


@njit(fastmath=True, cache=True)
def _row_bubbles(
    grid: Grid,
    bub: Bubbles,
    v: int,
    pts: RowPoints,
    wk: np.ndarray,
    spec: np.ndarray,
    loss: np.ndarray,
    shadow_on: bool,
):
    """Air bubbles: black inside, a bright cap facing the beam, strong loss below."""
    qx, qy, qz, inside = pts.qx, pts.qy, pts.qz, pts.inside
    R = grid.rot
    dz = grid.dz_mm
    c = bub.center_mm
    rad = bub.radius_mm
    refl = bub.reflectivity
    for k in range(rad.shape[0]):
        for u in range(grid.width_px):
            if not inside[u]:
                continue
            ddx = qx[u] - c[k, 0]
            ddy = qy[u] - c[k, 1]
            ddz = qz[u] - c[k, 2]
            reach = rad[k] + dz
            if abs(ddx) > reach or abs(ddy) > reach or abs(ddz) > reach:
                continue
            d = math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz)
            if d < rad[k]:
                for j in range(wk.shape[0]):
                    wk[j, u] = 0.0
                if shadow_on:
                    loss[u] += 40.0 * dz / rad[k]
            elif d < rad[k] + dz:  # the top surface of the bubble faces the beam
                cb = abs(ddx * R[0, 2] + ddy * R[1, 2] + ddz * R[2, 2]) / (d + 1e-12)
                spec[u] += refl[k] * cb**2 * 400.0


@njit(parallel=True, fastmath=True, cache=True)
def scatter_kernel(
    grid: Grid,
    dent: Indentation,
    ves: Vessels,
    bub: Bubbles,
    block: Block,
    reg: Regions,
    tex: Texture,
    sw: Switches,
    n_chunks: int,
    out: ScatterField,
) -> None:
    """Complex scatter amplitude, attenuation, loss and lumen radius of every pixel (stage 2).
    Rows are dealt to ``n_chunks`` chunks (one per thread; interleaved, for balance),
    each allocating its row buffers once."""
    W = grid.width_px
    H = grid.height_px
    n_el = tex.el_weights.shape[1]
    seedmix = _mix(np.uint64(tex.seed) * np.uint64(0x27D4EB2F165667C5) + np.uint64(1))
    n_chunks = max(min(n_chunks, H), 1)
    for c in prange(n_chunks):
        buf = np.empty((9, W))
        qx, qy, qz, amp, spec, loss, fluid, sre, sim = (
            buf[0],
            buf[1],
            buf[2],
            buf[3],
            buf[4],
            buf[5],
            buf[6],
            buf[7],
            buf[8],
        )
        wk = np.empty((n_el, W))
        inside = np.empty(W, np.bool_)
        in_vessel = np.empty(W, np.bool_)
        region = np.empty(W, np.int64)
        pts = RowPoints(qx, qy, qz, inside, region)
        scratch = np.empty(max(n_el, 7))
        feet = np.empty((5, W))
        seg_of = np.empty(W, np.int64)
        near_u = np.empty(W, np.int64)
        for v in range(c, H, n_chunks):
            _row_points(grid, dent, block, reg, v, pts)
            _row_tissue(grid, reg, tex, sw, v, pts, amp, spec, loss, scratch)
            for j in range(n_el):
                wk[j] = amp
            fluid[:] = 0.0
            in_vessel[:] = False
            if ves.n_vessels > 0:
                _row_vessels(
                    grid,
                    ves,
                    tex,
                    v,
                    pts,
                    sw.texture,
                    wk,
                    spec,
                    loss,
                    fluid,
                    in_vessel,
                    out.rho,
                    scratch,
                    feet,
                    seg_of,
                    near_u,
                )
            if bub.radius_mm.shape[0] > 0:
                _row_bubbles(grid, bub, v, pts, wk, spec, loss, sw.shadowing)
            if sw.speckle:
                _row_speckle(grid, tex, reg, seedmix, pts, tex.el_weights[v], wk, sre, sim)
            else:  # no speckle: the mean amplitude over the slice
                _row_mean_amplitude(tex.el_weights[v], wk, sre, sim)
            _row_store(grid, tex, sw, v, pts, sre, sim, spec, loss, fluid, reg, out)


@njit(fastmath=True, cache=True)
def _row_mean_amplitude(wrow: np.ndarray, wk: np.ndarray, sre: np.ndarray, sim: np.ndarray):
    """Without speckle: the rms amplitude over the slice samples (a smooth image)."""
    for u in range(sre.shape[0]):
        acc = 0.0
        for j in range(wk.shape[0]):
            acc += wrow[j] * wrow[j] * wk[j, u] * wk[j, u]
        sre[u] = math.sqrt(acc)
        sim[u] = 0.0


@njit(fastmath=True, cache=True)
def _row_store(
    grid: Grid,
    tex: Texture,
    sw: Switches,
    v: int,
    pts: RowPoints,
    sre: np.ndarray,
    sim: np.ndarray,
    spec: np.ndarray,
    loss: np.ndarray,
    fluid: np.ndarray,
    reg: Regions,
    out: ScatterField,
):
    """Complex scatter amplitude (speckle plus specular echoes), attenuation and loss maps of row v."""
    inside, region = pts.inside, pts.region
    W = grid.width_px
    zpd = grid.z0_mm + v * grid.dz_mm
    ring = 1.0 + 3.0 * math.exp(-zpd / 0.4) if zpd < 1.2 else 1.0  # lens / coupling-gel ring-down
    alpha_reg = reg.alpha_db_cm_mhz
    re, im, alpha, lo, ins = out.re, out.im, out.alpha, out.loss, out.inside
    for u in range(W):
        if not inside[u]:
            re[v, u] = 0.0
            im[v, u] = 0.0
            alpha[v, u] = 0.0
            lo[v, u] = 0.0
            ins[v, u] = 0
            continue
        s = spec[u] if sw.specular else 0.0
        re[v, u] = ring * sre[u] + s
        im[v, u] = ring * sim[u]
        f = fluid[u] if sw.enhancement else 0.0
        at = alpha_reg[region[u]]
        alpha[v, u] = at + (FLUID_ALPHA_DB_CM_MHZ - at) * f
        lo[v, u] = loss[u] if sw.shadowing else 0.0
        ins[v, u] = 1


@njit(cache=True)
def select_segments(
    seg_a: np.ndarray,
    seg_b: np.ndarray,
    seg_vessel: np.ndarray,
    seg_r0: np.ndarray,
    seg_r1: np.ndarray,
    reach_mm: np.ndarray,
    T: np.ndarray,
    T_pw: np.ndarray,
    grid_mm: np.ndarray,
    W: int,
    H: int,
    indent_mm: float,
) -> tuple[np.ndarray, ...]:
    """The vessels' segments within reach of the image plane (geometry stage):
    per segment its start, vector, 1/|d|^2, vertical semi-axis direction n1 (probe z
    made perpendicular to it), radii and |elevation axis perpendicular to it|; per
    vessel (``seg_vessel`` ascending) its first/last+1 selected segment and the pixel
    box the selected segments cover (empty, u0 > u1, when none). ``grid_mm`` = half
    array length, depth, eps0, dx, dz. Undeformed depth is larger than the displayed
    one, so boxes reach ``indent_mm`` higher."""
    half, depth, eps0, dx, dz = grid_mm[0], grid_mm[1], grid_mm[2], grid_mm[3], grid_mm[4]
    n_v = reach_mm.shape[0]
    n_s = seg_a.shape[0]
    near = np.zeros(n_s, np.bool_)
    box = np.empty((MAX_VESSELS, 4), np.int64)
    box[:, 0] = 1
    box[:, 1] = 0
    box[:, 2] = 1
    box[:, 3] = 0
    lim = np.empty((n_v, 4))
    lim[:, 0] = 1e30
    lim[:, 1] = -1e30
    lim[:, 2] = 1e30
    lim[:, 3] = -1e30
    pa = np.empty(3)
    pb = np.empty(3)
    for s in range(n_s):
        k = seg_vessel[s]
        for i in range(3):
            pa[i] = T_pw[i, 0] * seg_a[s, 0] + T_pw[i, 1] * seg_a[s, 1] + T_pw[i, 2] * seg_a[s, 2] + T_pw[i, 3]
            pb[i] = T_pw[i, 0] * seg_b[s, 0] + T_pw[i, 1] * seg_b[s, 1] + T_pw[i, 2] * seg_b[s, 2] + T_pw[i, 3]
        r = reach_mm[k]
        lo_x, hi_x = min(pa[0], pb[0]) - r, max(pa[0], pb[0]) + r
        lo_y, hi_y = min(pa[1], pb[1]) - r, max(pa[1], pb[1]) + r
        lo_z, hi_z = min(pa[2], pb[2]) - r, max(pa[2], pb[2]) + r
        if lo_y <= 0.0 <= hi_y and hi_x >= -half and lo_x <= half and hi_z >= -1.0 and lo_z <= depth + eps0 + 20.0:
            near[s] = True
            lim[k, 0] = min(lim[k, 0], lo_x)
            lim[k, 1] = max(lim[k, 1], hi_x)
            lim[k, 2] = min(lim[k, 2], lo_z - max(indent_mm, 0.0))
            lim[k, 3] = max(lim[k, 3], hi_z)
    n_sel = 0
    for s in range(n_s):
        n_sel += near[s]
    a = np.empty((n_sel, 3))
    d = np.empty((n_sel, 3))
    il2 = np.empty(n_sel)
    n1 = np.empty((n_sel, 3))
    r0 = np.empty(n_sel)
    r1 = np.empty(n_sel)
    sin_el = np.empty(n_sel)
    lo = np.zeros(MAX_VESSELS, np.int64)
    hi = np.zeros(MAX_VESSELS, np.int64)
    j = 0
    for k in range(n_v):
        lo[k] = j
        for s in range(n_s):
            if seg_vessel[s] != k or not near[s]:
                continue
            L2 = 0.0
            for i in range(3):
                a[j, i] = seg_a[s, i]
                d[j, i] = seg_b[s, i] - seg_a[s, i]
                L2 += d[j, i] * d[j, i]
            L2 = max(L2, 1e-12)
            il2[j] = 1.0 / L2
            inv_l = 1.0 / math.sqrt(L2)
            tz = (d[j, 0] * T[0, 2] + d[j, 1] * T[1, 2] + d[j, 2] * T[2, 2]) * inv_l
            ty = (d[j, 0] * T[0, 1] + d[j, 1] * T[1, 1] + d[j, 2] * T[2, 1]) * inv_l
            nn = 0.0
            for i in range(3):
                n1[j, i] = T[i, 2] - tz * d[j, i] * inv_l
                nn += n1[j, i] * n1[j, i]
            nn = 1.0 / (math.sqrt(nn) + 1e-12)
            for i in range(3):
                n1[j, i] *= nn
            sin_el[j] = math.sqrt(max(1.0 - ty * ty, 0.0))
            r0[j] = seg_r0[s]
            r1[j] = seg_r1[s]
            j += 1
        hi[k] = j
        if hi[k] > lo[k]:
            box[k, 0] = max(int(math.floor((lim[k, 0] + half) / dx)) - 1, 0)
            box[k, 1] = min(int(math.ceil((lim[k, 1] + half) / dx)) + 1, W - 1)
            box[k, 2] = max(int(math.floor((lim[k, 2] - eps0) / dz)) - 1, 0)
            box[k, 3] = min(int(math.ceil((lim[k, 3] - eps0) / dz)) + 1, H - 1)
    return a, d, il2, n1, r0, r1, sin_el, lo, hi, box


# ---------------------------------------------------------------------------------
# PSF, attenuation, echo power (only the heavy kernels run in parallel: on a loaded
# machine every parallel region waits for its slowest thread)


@njit(inline="always")
def _reflect(i: int, n: int):
    """Index with BORDER_REFLECT (fedcba|abcdef|fedcba)."""
    while i < 0 or i >= n:
        i = -i - 1 if i < 0 else 2 * n - 1 - i
    return i


@njit(parallel=True, fastmath=True, cache=True)
def psf_kernel(
    re: np.ndarray, im: np.ndarray, k_ax: np.ndarray, k_lat: np.ndarray, out_re: np.ndarray, out_im: np.ndarray
) -> None:
    """Separable PSF: axial kernel ``k_ax`` then, per row, the lateral kernel
    ``k_lat[v]`` (the beam width depends on depth). Reflecting borders."""
    H, W = re.shape
    ha = (k_ax.shape[0] - 1) // 2
    hl = (k_lat.shape[1] - 1) // 2
    for v in prange(H):
        tr = np.zeros(W + 2 * hl, np.float32)
        ti = np.zeros(W + 2 * hl, np.float32)
        for a in range(-ha, ha + 1):
            vv = _reflect(v + a, H)
            w = k_ax[a + ha]
            for u in range(W):
                tr[hl + u] += w * re[vv, u]
                ti[hl + u] += w * im[vv, u]
        for p in range(hl):
            tr[hl - 1 - p] = tr[hl + _reflect(-1 - p, W)]
            ti[hl - 1 - p] = ti[hl + _reflect(-1 - p, W)]
            tr[hl + W + p] = tr[hl + _reflect(W + p, W)]
            ti[hl + W + p] = ti[hl + _reflect(W + p, W)]
        for u in range(W):
            out_re[v, u] = 0.0
            out_im[v, u] = 0.0
        for s in range(2 * hl + 1):
            w = k_lat[v, s]
            if w == 0.0:
                continue
            for u in range(W):
                out_re[v, u] += w * tr[u + s]
                out_im[v, u] += w * ti[u + s]


@njit(inline="always")
def _blur_row(src: np.ndarray, v: int, k: np.ndarray, out_row: np.ndarray, pad: np.ndarray):
    """Lateral blur of row v of ``src`` with kernel ``k`` (clamped borders) into
    ``out_row`` over the span the row's non-zero values reach; ``pad`` is scratch of
    width W + len(k) - 1. Leaves an all-zero row untouched (zero)."""
    W = src.shape[1]
    lo = W
    hi = -1
    for u in range(W):
        if src[v, u] != 0.0:
            lo = min(lo, u)
            hi = u
    if hi < 0:
        return
    h = (k.shape[0] - 1) // 2
    a = max(lo - h, 0)
    b = min(hi + h + 1, W)
    for i in range(b - a + 2 * h):  # pad[i] = src[v, a - h + i], clamped
        pad[i] = src[v, min(max(a - h + i, 0), W - 1)]
    for s in range(2 * h + 1):
        w = k[s]
        for u in range(b - a):
            out_row[a + u] += w * pad[u + s]


@njit(fastmath=True, cache=True)
def excess_loss_kernel(
    alpha: np.ndarray,
    loss: np.ndarray,
    alpha_ref: float,
    db_per_alpha_row: float,
    k_alpha: np.ndarray,
    k_loss: np.ndarray,
    out_db: np.ndarray,
) -> None:
    """Round-trip loss in dB beyond the nominal ``alpha_ref`` along every beam
    (column): the cumulative sum over depth of the laterally blurred excess
    attenuation (the transmit beam is ~1-2 mm wide, so enhancement edges are
    soft) plus the blurred transmission loss. Negative where the beam crossed
    fluid (posterior enhancement), positive below bubbles and grazing walls."""
    H, W = alpha.shape
    ba = np.zeros((H, W), np.float32)
    bl = np.zeros((H, W), np.float32)
    excess = np.empty((H, W), np.float32)
    n_pad = W + max(k_alpha.shape[0], k_loss.shape[0])
    for v in range(H):
        for u in range(W):
            excess[v, u] = alpha[v, u] - alpha_ref
        pad = np.empty(n_pad, np.float32)
        _blur_row(excess, v, k_alpha, ba[v], pad)
        _blur_row(loss, v, k_loss, bl[v], pad)
    acc = np.zeros(W, np.float32)
    for v in range(H):
        for u in range(W):
            acc[u] += db_per_alpha_row * ba[v, u] + 2.0 * bl[v, u]
            out_db[v, u] = acc[u]


@njit(fastmath=True, cache=True)
def echo_power_kernel(
    re: np.ndarray,
    im: np.ndarray,
    att: np.ndarray,
    row_amp: np.ndarray,
    row_gain: np.ndarray,
    noise_amp: float,
    noise: np.ndarray,
    ox: int,
    oy: int,
    out: np.ndarray,
) -> None:
    """|field * attenuation + electronic noise|^2 * TGC^2: the noise enters before
    TGC, so it rises with depth. ``att`` is the per-pixel excess factor,
    ``row_amp`` the nominal attenuation of the row, ``row_gain`` TGC and focal gain."""
    H, W = re.shape
    cols = np.empty(W, np.int64)
    for u in range(W):
        cols[u] = (u + ox) % NOISE_TABLE
    for v in range(H):
        g2 = row_gain[v] * row_gain[v]
        ra = row_amp[v]
        nr = noise[0, (v + oy) % NOISE_TABLE]  # a window of a fixed Gaussian table, shifted per frame
        ni = noise[1, (v + oy) % NOISE_TABLE]
        for u in range(W):
            a = att[v, u] * ra
            x = re[v, u] * a + noise_amp * nr[cols[u]]
            y = im[v, u] * a + noise_amp * ni[cols[u]]
            out[v, u] = (x * x + y * y) * g2


# ---------------------------------------------------------------------------------
# masks


@njit(cache=True)
def mask_kernel(
    grid: Grid, dent: Indentation, ves: Vessels, rho: np.ndarray, band: np.ndarray, n_sub: int, out: np.ndarray
) -> None:
    """Lumen mask of every vessel k into out[k]: pixels within ``band[k]`` (in rho)
    of the boundary are supersampled n_sub x n_sub and kept when at least half their
    area is lumen; the others by their centre (a boundary that is straight across a
    pixel leaves half its area on the centre's side, so only pixels whose centre
    lies within the boundary's sagitta of it need the samples)."""
    H = out.shape[1]
    for v in range(H):
        for k in range(ves.n_vessels):
            if ves.box[k, 2] <= v <= ves.box[k, 3]:
                _mask_row(grid, dent, ves, rho, k, band[k], n_sub, v, out[k])


@njit(cache=True)
def _mask_row(
    grid: Grid,
    dent: Indentation,
    ves: Vessels,
    rho: np.ndarray,
    k: int,
    band: np.ndarray,
    n_sub: int,
    v: int,
    out: np.ndarray,
):
    R = grid.rot
    t = grid.origin_mm
    col = dent.col_mm
    sa, sd, il2, n1, r0, r1 = ves.seg_a, ves.seg_d, ves.seg_il2, ves.seg_n1, ves.seg_r0, ves.seg_r1
    lo = ves.seg_lo[k]
    hi = ves.seg_hi[k]
    flat = ves.flat[k]
    widen = ves.widen[k]
    hint = -1
    for u in range(ves.box[k, 0], ves.box[k, 1] + 1):
        rk = rho[k, v, u]
        if abs(rk - 1.0) >= band:
            out[v, u] = 1 if rk < 1.0 else 0
            continue
        cnt = 0
        for a in range(n_sub):
            zpd = grid.z0_mm + (v - 0.5 + (a + 0.5) / n_sub) * grid.dz_mm
            zu = _undeformed_depth(zpd, col[u], dent.decay_depth_mm, dent.enabled)
            for b in range(n_sub):
                xp = grid.x0_mm + (u - 0.5 + (b + 0.5) / n_sub) * grid.dx_mm
                qx = R[0, 0] * xp + R[0, 2] * zu + t[0]
                qy = R[1, 0] * xp + R[1, 2] * zu + t[1]
                qz = R[2, 0] * xp + R[2, 2] * zu + t[2]
                if lo <= hint < hi:  # closest segment (see _walk_segments)
                    ts, ox, oy, oz, d2 = _seg_foot(qx, qy, qz, hint, sa, sd, il2)
                    if not (0.0 < ts < 1.0):
                        hint, ts, ox, oy, oz, d2 = _walk_segments(qx, qy, qz, hint, lo, hi, sa, sd, il2)
                else:
                    hint, ts, ox, oy, oz, d2 = _scan_segments(qx, qy, qz, lo, hi, sa, sd, il2)
                if hint >= 0 and lumen_rho(hint, ts, ox, oy, oz, d2, n1, r0, r1, flat, widen)[0] < 1.0:
                    cnt += 1
        out[v, u] = 1 if 2 * cnt >= n_sub * n_sub else 0
