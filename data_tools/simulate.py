"""``usseg-data simulate``: phantom sweeps rendered into a usseg dataset.

Every sweep is planned from ``(seed, sweep index)`` alone, so the output is the
same whatever the worker count or sharding, and a killed run re-run with the
same command renders only the frames that are missing (each frame is written
atomically, image first and mask last).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import sys
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from usseg.appearance import apply_appearance, draw_appearance
from usseg.atomic import atomic_write_json, atomic_write_png, remove_leftovers
from usseg.cli_util import UsageError, parse_choices, parse_range
from usseg.dataset import (
    MANIFEST_NAME,
    DatasetError,
    frame_intact,
    read_manifest,
    write_frame,
    write_manifest,
)
from usseg.geometry import axis_angle_matrix, make_transform, probe_rotation
from usseg.phantom import (
    CylinderSurface,
    FlatSurface,
    Phantom,
    Reflector,
    TissueParams,
    Vessel,
    fat_lobules,
    neck_layers,
    neck_vessels,
    random_layers,
    walls_in_their_tissue,
)
from usseg.settings import AcquisitionSettings, SettingsError
from usseg.simulator import Simulator, grey_mapping

CONFIG_NAME = "generator.json"


@dataclass(frozen=True)
class SimConfig:
    """Ranges (lo, hi) are drawn uniformly per sweep; lo == hi pins the value."""

    n: int = 1000
    seed: int = 0
    frames_per_sweep: int = 40
    sweep_length_mm: float = 60.0
    frequency_mhz: tuple = (6.0, 8.5)
    dynamic_range_db: tuple = (70.0, 95.0)
    depth_mm: tuple = (35.0, 45.0)
    focus_mm: tuple = (12.0, 28.0)
    gain_db: tuple = (-8.0, 8.0)
    radius_mm: tuple = (4.0, 7.5)  # choices, unless radius_is_range
    radius_is_range: bool = False
    tilt_deg: tuple = (0.0, 30.0)  # orientation error of the image plane to the vessel
    force_n: tuple = (1.0, 15.0)
    no_vessel: bool = False  # homogeneous phantom (speckle checks)
    no_vessel_rate: float = 0.05  # frames with the vessel out of view
    distractor_rate: float = 0.3  # sweeps with a second (vein) vessel
    surface: str = "mixed"  # flat | cylinder | mixed
    scene: str = "phantom"  # phantom (the paper's gel) | anatomy (in-vivo-like layers) | neck | mixed
    appearance: str = "none"  # none (as rendered) | scanner (usseg.appearance: a random scanner look per frame)
    lateral_mm: float = 6.0  # the probe's lateral offset from the target: a smooth walk within +-lateral_mm
    wall_contrast: str = "gel"  # gel: vessel walls 1-3x the gel's echogenicity | tissue: 0.5-3x their own region's
    # the lumen's clutter amplitude in dB of the gel, drawn per scene (None: TissueParams' -44 dB, a clean lumen);
    # real lumens show haze from reverberation, side lobes and slow flow that a black lumen never teaches
    lumen_echo_db: tuple | None = None
    # first reverberation between the probe face and the tissue, dB below the direct echo, drawn per scene (None:
    # none): real lumens hold copies of the fascia above them, strongest under bright superficial lines
    reverberation_db: tuple | None = None
    # share of neck sweeps whose subcutaneous fat is dark lobules between thin septa (usseg.phantom.fat_lobules)
    fat_lobule_rate: float = 0.0
    # with wall_contrast "tissue": every vessel wall's echogenicity over its tissue's, LO:HI (None: 0.5-3 for
    # the carotid, 0.5-2 for the jugular, 0.7-3 for small vessels)
    wall_ratio: tuple | None = None
    # how fast a vessel wall's specular echo fades as its normal turns from the beam, |cos|^n, n LO:HI drawn per
    # scene (None: 4, which lights the wall up to ~60 deg off the beam: a ring). Where the carotid's edge faces
    # 30-60 deg off the beam, real frames rise to the tissue's grey with no rim; n = 4 peaks at twice it there
    # (benchmarks/sim_vs_real.py), and fainter diffuse walls (wall_ratio 0.2-0.8) leave that rim as it is
    wall_specular_exponent: tuple | None = None
    # share of the tissue's nominal round-trip loss that the TGC makes up, LO:HI drawn per scene (None: all of it).
    # Sonographers set TGC by eye for the target's depth and leave the deep field dark: 0:0.5 at 9-12 MHz gives
    # the real frames' near-black share (72 %), but not their posterior enhancement (1.5x against 3.4x;
    # benchmarks/sim_vs_real.py, README issue-12 section)
    tgc_compensation: tuple | None = None

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _u(rng, lohi) -> float:
    lo, hi = lohi
    return float(lo if lo == hi else rng.uniform(lo, hi))


def _smooth_walk(rng, n: int, lo: float, hi: float, knots: int = 4) -> np.ndarray:
    """A smooth random curve in [lo, hi] over n frames (cubic through random knots)."""
    if lo == hi or n == 1:
        return np.full(n, lo)
    xk = np.linspace(0, n - 1, knots)
    yk = rng.uniform(lo, hi, knots)
    from scipy.interpolate import CubicSpline

    return np.clip(CubicSpline(xk, yk, bc_type="natural")(np.arange(n)), lo, hi)


def check_config(cfg: SimConfig) -> None:
    """Reject impossible settings up front, with what to change."""
    if cfg.n <= 0:
        raise UsageError(f"--n {cfg.n}: must be at least 1")
    corners = [
        AcquisitionSettings(frequency_mhz=f, dynamic_range_db=d, depth_mm=z, focus_mm=fc, gain_db=g)
        for f in cfg.frequency_mhz
        for d in cfg.dynamic_range_db
        for z in cfg.depth_mm
        for fc in cfg.focus_mm
        for g in cfg.gain_db
    ]
    for s in corners:
        try:
            s.validate()
        except SettingsError as e:
            raise UsageError(f"setting out of range: {e}") from None
    if not cfg.no_vessel:
        rmax = max(cfg.radius_mm)
        if min(cfg.radius_mm) <= 0:
            raise UsageError("--radius-mm: radii must be > 0 mm")
        if 2 * rmax + 6.0 > min(cfg.depth_mm):
            raise UsageError(
                f"--radius-mm {rmax}: a vessel of this radius does not fit in a {min(cfg.depth_mm)} mm deep image; "
                "use a smaller radius or a larger --depth-mm"
            )
    if not (0 <= cfg.lateral_mm <= 18.0):
        raise UsageError(f"--lateral-mm {cfg.lateral_mm}: must be within 0..18 mm (half the 37.5 mm array)")
    if not (0 <= cfg.no_vessel_rate <= 1):
        raise UsageError("--no-vessel-rate must be within 0..1")
    if not (0 <= cfg.fat_lobule_rate <= 1):
        raise UsageError(f"--fat-lobule-rate {cfg.fat_lobule_rate:g}: must be within 0..1 (a share of the sweeps)")
    if not (0 <= cfg.distractor_rate <= 1):
        raise UsageError("--distractor-rate must be within 0..1")
    if not (0 <= min(cfg.tilt_deg) and max(cfg.tilt_deg) < 80):
        raise UsageError("--tilt-deg must be within 0..80 degrees")
    if min(cfg.force_n) < 0 or max(cfg.force_n) > 25:
        raise UsageError("--force-n must be within 0..25 N (the robot's safety limit)")
    _check_db_range(
        "--reverberation-db",
        cfg.reverberation_db,
        (-60.0, -10.0),
        "of the direct echo (a probe face and skin reflect a few percent of the power at most)",
    )
    se = cfg.wall_specular_exponent
    if se is not None and not 1.0 <= se[0] <= se[1] <= 200.0:
        raise UsageError(f"--wall-specular-exponent {se[0]:g}:{se[1]:g}: must lie within 1..200 (|cos|^n)")
    tc = cfg.tgc_compensation
    if tc is not None and not 0.0 <= tc[0] <= tc[1] <= 1.0:
        raise UsageError(
            f"--tgc-compensation {tc[0]:g}:{tc[1]:g}: must lie within 0..1 (the share of the tissue's round-trip "
            "loss the TGC makes up)"
        )
    wr = cfg.wall_ratio
    if wr is not None and (cfg.wall_contrast != "tissue" or not 0.05 <= wr[0] <= wr[1] <= 5.0):
        raise UsageError(
            f"--wall-ratio {wr[0]:g}:{wr[1]:g}: needs --wall-contrast tissue and must lie within 0.05..5 "
            "(the wall's echogenicity over its tissue's)"
        )
    _check_db_range("--lumen-echo-db", cfg.lumen_echo_db, (-80.0, -6.0),
                    "of the gel (a lumen as bright as the tissue around it is no lumen)")  # fmt: skip


def _check_db_range(flag: str, lohi: tuple | None, limits: tuple[float, float], why: str) -> None:
    """An optional LO:HI dB range must lie within ``limits``; ``why`` says relative to what, and why."""
    if lohi is not None and not limits[0] <= lohi[0] <= lohi[1] <= limits[1]:
        raise UsageError(f"{flag} {lohi[0]:g}:{lohi[1]:g}: must lie within {limits[0]:g}..{limits[1]:g} dB {why}")


def _draw_target_axis(
    cfg: SimConfig, rng: np.random.Generator, depth_mm: float
) -> tuple[float, float, float, np.ndarray]:
    """The target's radius, centre depth, path length and start point (the first draws of every scene)."""
    if cfg.radius_is_range:
        radius = _u(rng, cfg.radius_mm)
    else:
        radius = float(rng.choice(np.asarray(cfg.radius_mm)))
    depth_c = rng.uniform(radius + 3.0, min(depth_mm - radius - 3.0, radius + 22.0))
    L = cfg.sweep_length_mm + 80.0
    return radius, depth_c, L, np.array([0.0, -L / 2, -depth_c])


def _plan_vessels(cfg: SimConfig, rng: np.random.Generator, depth_mm: float, anatomy: bool) -> tuple[list, float]:
    """The target vessel (straight, curved or with an aneurysm) and maybe a distractor vein; draws from ``rng``
    in a fixed order, so a sweep's plan depends on (seed, sweep) alone."""
    vessels: list = []
    radius, depth_c, L, start = _draw_target_axis(cfg, rng, depth_mm)
    kind = rng.choice(["straight", "curved", "aneurysm"], p=[0.6, 0.25, 0.15])
    if kind == "curved":
        v = Vessel.curved(
            start,
            (0, 1, 0),
            L,
            radius,
            amplitude_mm=rng.uniform(2, 6),
            wavelength_mm=rng.uniform(80, 160),
            name="target",
            wall_thickness_mm=rng.uniform(0.5, 1.2),
        )
    else:
        v = Vessel.straight(start, start + (0, L, 0), radius, name="target", wall_thickness_mm=rng.uniform(0.5, 1.2))
        if kind == "aneurysm":
            v = v.with_aneurysm(rng.uniform(0.4, 0.6), rng.uniform(15, 30), rng.uniform(1.3, 1.8))
    vessels.append(v)
    if rng.uniform() < (max(cfg.distractor_rate, 0.6) if anatomy else cfg.distractor_rate):
        r2 = rng.uniform(2.0, 5.0)
        side = rng.choice([-1, 1]) * (radius + r2 + rng.uniform(2.0, 8.0))
        z2 = -float(np.clip(depth_c + rng.uniform(-4, 4), r2 + 2, depth_mm - r2 - 2))
        vessels.append(
            Vessel.straight(
                (side, -L / 2, z2),
                (side, L / 2, z2),
                r2,
                name="distractor",
                is_target=False,
                compliance=3.0,
                wall_thickness_mm=0.3,
                wall_echogenicity=1.5,
            )
        )
    return vessels, radius


def _plan_neck_vessels(cfg: SimConfig, rng: np.random.Generator, depth_mm: float) -> tuple[list, float, float]:
    """A transverse neck: the carotid (straight or gently curved, stiff, with an echogenic wall) and the
    veins beside it (``usseg.phantom.neck_vessels``); also the depth of the carotid's top, where the
    muscle layers above it end."""
    radius, depth_c, L, start = _draw_target_axis(cfg, rng, depth_mm)
    kind = rng.choice(["straight", "curved", "aneurysm"], p=[0.75, 0.25, 0.0])
    wall = dict(
        wall_thickness_mm=rng.uniform(0.4, 1.0),
        wall_echogenicity=rng.uniform(1.0, 2.5),
        wall_reflectivity=rng.uniform(0.06, 0.3),
        compliance=rng.uniform(0.2, 0.8),
    )
    if kind == "curved":
        amplitude, wavelength = rng.uniform(1, 3), rng.uniform(80, 160)
        v = Vessel.curved(start, (0, 1, 0), L, radius, amplitude, wavelength, name="target", **wall)
    else:
        v = Vessel.straight(start, start + (0, L, 0), radius, name="target", **wall)
    return [v, *neck_vessels(rng, v, depth_mm, L)], radius, depth_c - radius


def plan_sweep(cfg: SimConfig, sweep: int) -> tuple[Phantom, AcquisitionSettings, list[dict], float]:
    """Phantom, settings and per-frame probe poses of one sweep (deterministic)."""
    rng = np.random.default_rng([cfg.seed, sweep, 17])
    settings = AcquisitionSettings(
        frequency_mhz=round(_u(rng, cfg.frequency_mhz), 3),
        dynamic_range_db=round(_u(rng, cfg.dynamic_range_db), 2),
        depth_mm=round(_u(rng, cfg.depth_mm), 2),
        gain_db=round(_u(rng, cfg.gain_db), 2),
        focus_mm=0.0,
    )
    focus = min(_u(rng, cfg.focus_mm), settings.depth_mm - 1.0)
    settings = settings.with_(focus_mm=round(focus, 2))
    neck = cfg.scene == "neck"
    anatomy = neck or cfg.scene == "anatomy" or (cfg.scene == "mixed" and rng.uniform() < 0.5)
    tissue = TissueParams(  # in vivo: few pulp-like bright specks, more attenuation than gel
        pulp_g_per_l=rng.uniform(0.3, 2.0) if neck else rng.uniform(3.0, 5.0),
        attenuation_db_cm_mhz=rng.uniform(0.5, 1.0) if neck else rng.uniform(0.3, 0.7),
        density_variation=rng.uniform(0.3, 0.6) if anatomy else rng.uniform(0.1, 0.35),
        contact_stiffness_n_per_mm=rng.uniform(2.0, 4.0),
    )
    if cfg.lumen_echo_db is not None:  # own stream: the default scenes stay as they were
        db = _u(np.random.default_rng([cfg.seed, sweep, 31]), cfg.lumen_echo_db)
        tissue = replace(tissue, lumen_echogenicity=float(10.0 ** (db / 20.0)))
    if cfg.tgc_compensation is not None:  # own stream
        share = _u(np.random.default_rng([cfg.seed, sweep, 59]), cfg.tgc_compensation)
        slope = share * 2.0 * tissue.attenuation_db_cm_mhz * settings.frequency_mhz
        settings = settings.with_(tgc_slope_db_per_cm=round(slope, 3))
    if cfg.reverberation_db is not None:  # own stream
        tissue = replace(
            tissue, reverberation_db=_u(np.random.default_rng([cfg.seed, sweep, 41]), cfg.reverberation_db)
        )
    if cfg.surface == "cylinder" or (cfg.surface == "mixed" and rng.uniform() < 0.25):
        # the neck is flatter than an arm: no uncoupled probe edges
        surface = CylinderSurface(radius_mm=float(rng.uniform(80.0, 150.0) if neck else rng.uniform(35.0, 60.0)))
    else:
        surface = FlatSurface()
    vessel_top = 12.0
    if cfg.no_vessel:
        vessels, radius = [], 0.0
    elif neck:
        vessels, radius, vessel_top = _plan_neck_vessels(cfg, rng, settings.depth_mm)
    else:
        vessels, radius = _plan_vessels(cfg, rng, settings.depth_mm, anatomy)
    reflectors = tuple(
        Reflector(
            (float(rng.uniform(-15, 15)), float(rng.uniform(-60, 60)), -float(rng.uniform(3, 30))),
            float(rng.uniform(0.3, 1.0)),
        )
        for _ in range(int(rng.integers(0, 3)))
    )
    if neck:
        layers = neck_layers(rng, settings.depth_mm, vessel_top_mm=vessel_top)
        frng = np.random.default_rng([cfg.seed, sweep, 43])  # own stream: the default scenes stay as they were
        if frng.uniform() < cfg.fat_lobule_rate:
            layers = fat_lobules(frng, layers)
    else:
        layers = random_layers(rng, settings.depth_mm) if anatomy else ()
    if cfg.wall_contrast == "tissue" and layers:  # own stream: the default scenes stay as they were
        wrng = np.random.default_rng([cfg.seed, sweep, 29])
        vessels = list(walls_in_their_tissue(wrng, tuple(vessels), layers, cfg.wall_ratio))
    if cfg.wall_specular_exponent is not None:  # own stream
        n = _u(np.random.default_rng([cfg.seed, sweep, 53]), cfg.wall_specular_exponent)
        vessels = [replace(v, wall_specular_exponent=n) for v in vessels]
    phantom = Phantom(
        vessels=tuple(vessels),
        surface=surface,
        tissue=tissue,
        reflectors=reflectors,
        seed=int(rng.integers(0, 2**31 - 1)),
        layers=layers,
    )
    return phantom, settings, _plan_probe_path(cfg, rng, phantom, radius), radius


def _plan_probe_path(cfg: SimConfig, rng: np.random.Generator, phantom: Phantom, radius: float) -> list[dict]:
    """Per-frame probe poses along the sweep: yawed off the vessel, rocked, pressed in; some frames beside it."""
    vessels, surface, tissue = phantom.vessels, phantom.surface, phantom.tissue
    n = cfg.frames_per_sweep
    y = np.linspace(-cfg.sweep_length_mm / 2, cfg.sweep_length_mm / 2, n) * (1 if rng.uniform() < 0.5 else -1)
    yaw = np.radians(_smooth_walk(rng, n, *cfg.tilt_deg)) * rng.choice([-1, 1])
    rock = np.radians(_smooth_walk(rng, n, -8.0, 8.0))  # rocking about the array axis
    lat = _smooth_walk(rng, n, -cfg.lateral_mm, cfg.lateral_mm)
    force = _smooth_walk(rng, n, *cfg.force_n)
    absent = rng.uniform(size=n) < cfg.no_vessel_rate
    frames = []
    for i in range(n):
        x = lat[i] + (rng.choice([-1, 1]) * rng.uniform(radius + 20, radius + 26) if absent[i] else 0.0)
        if vessels:
            # follow the (possibly curved) vessel laterally
            _, s, _, _ = vessels[0].closest(np.array([[x, y[i], vessels[0].points[0, 2]]]))
            x = x + (vessels[0].point_at(float(s[0]))[0] if not absent[i] else 0.0)
        # probe upright on the local surface normal, yawed off the vessel, rocked
        n_out = surface.normal(x, y[i])
        Rz = axis_angle_matrix(n_out, yaw[i])
        R = Rz @ probe_rotation([0, 1, 0], -n_out)
        R = R @ axis_angle_matrix([1, 0, 0], rock[i])
        indent = force[i] / tissue.contact_stiffness_n_per_mm
        top = float(surface.height_mm(x, y[i]))
        T = make_transform(R, np.array([x, y[i], top]) - indent * n_out)
        frames.append({"T": T, "force_n": float(force[i]), "indent_mm": float(indent), "absent": bool(absent[i])})
    return frames


def _split_of(cfg: SimConfig, sweep: int) -> str:
    return "val" if np.random.default_rng([cfg.seed, sweep, 99]).uniform() < 0.1 else "train"


def _render_sweep(args):
    cfg, out, sweep, n_frames = args
    phantom, settings, frames, radius = plan_sweep(cfg, sweep)
    sim = Simulator(phantom)
    rows = []
    geom = settings.geometry()
    for i, fr in enumerate(frames[:n_frames]):
        name = f"s{sweep:05d}_f{i:03d}"
        frame = None
        look = draw_appearance(np.random.default_rng([cfg.seed, sweep, i, 23])) if cfg.appearance == "scanner" else None
        if not frame_intact(out, name, (settings.height_px, settings.width_px)):  # missing, empty or broken
            frame = sim.render(fr["T"], settings, noise_seed=sweep * 1000 + i)
            image, mask = frame.image, frame.mask
            if look is not None:
                image, mask = apply_appearance(image, mask, look, settings.dynamic_range_db)
            write_frame(out, name, image, mask, fsync=False)
            has = bool(mask.any())
        else:
            has = bool(cv2.imread(str(out / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE).any())
        tilt = None
        r_plane = None
        if phantom.targets:
            v = phantom.targets[0]
            _, s, r, tan = v.closest(fr["T"][:3, 3][None] + fr["T"][:3, 2][None] * 15.0)
            normal = fr["T"][:3, 1]
            tilt = float(np.degrees(np.arccos(np.clip(abs(normal @ tan[0]), 0, 1))))
            r_plane = float(r[0])
        rows.append(
            {
                "name": name,
                "sweep_id": f"sweep{sweep:05d}",
                "frame_index": i,
                "split": _split_of(cfg, sweep),
                "has_vessel": has,
                "vessel_radius_mm": r_plane,
                "tilt_deg": tilt,
                "force_n": round(fr["force_n"], 3),
                "indentation_mm": round(fr["indent_mm"], 3),
                "pixel_spacing_mm": list(geom.pixel_spacing_mm),
                **{k: v for k, v in settings.to_dict().items() if k not in ("width_px", "height_px")},
                "probe_pose": np.round(fr["T"], 5).tolist(),
                "phantom_seed": phantom.seed,
                "surface": phantom.surface.kind,
                "scene": "neck" if cfg.scene == "neck" else ("anatomy" if phantom.layers else "phantom"),
                **({"appearance": look.to_dict()} if look is not None else {}),
                "n_vessels": len(phantom.vessels),
                "attenuation_db_cm_mhz": round(phantom.tissue.attenuation_db_cm_mhz, 4),
                "pulp_g_per_l": round(phantom.tissue.pulp_g_per_l, 3),
            }
        )
        yield rows[-1], frame is not None


def _worker(args):
    return list(_render_sweep(args))


def _sweep_sizes(cfg: SimConfig) -> list[int]:
    n_sweeps = math.ceil(cfg.n / cfg.frames_per_sweep)
    sizes = [cfg.frames_per_sweep] * n_sweeps
    sizes[-1] = cfg.n - cfg.frames_per_sweep * (n_sweeps - 1)
    return sizes


def _prepare_out(out: Path, cfg: SimConfig) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {out}: cannot write there ({e.strerror}); choose a writable folder") from None
    try:
        read_manifest(out)
    except DatasetError as e:
        raise UsageError(str(e)) from None
    remove_leftovers(out, out / "images", out / "masks")  # temporary files of a killed run's frames
    cfg_path = out / CONFIG_NAME
    mine = {"generator": "usseg-data simulate", "config": cfg.to_dict()}
    if cfg_path.exists():
        try:
            old = json.loads(cfg_path.read_text())
        except json.JSONDecodeError:
            raise UsageError(
                f"{cfg_path}: truncated or corrupt generator record; delete it (frames are kept) and re-run"
            ) from None
        if old != mine:
            raise UsageError(
                f"{out} already holds a dataset simulated with other settings ({cfg_path}); use another --out or the same command"
            )
    else:
        atomic_write_json(cfg_path, mine)


def contact_sheet(out: Path, rows: list[dict], n: int = 16, seed: int = 0) -> Path:
    """PNG grid of sample frames with the mask outline in colour."""
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(rows), size=min(n, len(rows)), replace=False))
    tiles = []
    for k in pick:
        name = rows[k]["name"]
        img = cv2.imread(str(out / "images" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        msk = cv2.imread(str(out / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        cnts, _ = cv2.findContours((msk > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(rgb, cnts, -1, (0, 220, 0), 1)
        cv2.putText(rgb, name, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 255, 255), 1, cv2.LINE_AA)
        tiles.append(rgb)
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.vstack([np.hstack(tiles[i : i + 4]) for i in range(0, len(tiles), 4)])
    path = out / "contact_sheet.png"
    atomic_write_png(path, grid)
    return path


def run(
    cfg: SimConfig, out: Path, workers: int = 1, shard: tuple[int, int] = (1, 1), progress: bool = True
) -> dict | None:
    check_config(cfg)
    k, n_sh = shard
    _prepare_out(out, cfg)
    sizes = _sweep_sizes(cfg)
    mine = [s for s in range(len(sizes)) if s % n_sh == k - 1]
    jobs = [(cfg, out, s, sizes[s]) for s in mine]
    rows: list[dict] = []
    total = sum(sizes[s] for s in mine)
    bar = tqdm(
        total=total,
        desc=f"simulate {out.name}" + (f" shard {k}/{n_sh}" if n_sh > 1 else ""),
        unit="frame",
        disable=not progress,
        file=sys.stderr,
    )
    if workers > 1 and len(jobs) > 1:
        ctx = mp.get_context("spawn")  # fork-safe with numba's OpenMP layer
        with ctx.Pool(workers) as pool:
            for res in pool.imap_unordered(_worker, jobs):
                rows.extend(r for r, _ in res)
                bar.update(len(res))
    else:
        for job in jobs:
            for r, _ in _render_sweep(job):
                rows.append(r)
                bar.update(1)
    bar.close()
    info = {
        "image_size": [256, 256],
        "pixel_spacing_mm": None,  # varies with depth: see each frame's pixel_spacing_mm (lateral, axial)
        "generator": {"name": "usseg-data simulate", "config": cfg.to_dict()},
        "grey_mapping": grey_mapping(AcquisitionSettings()),
        "splits": {"by": "sweep", "val_fraction": 0.1, "seed": cfg.seed},
    }
    if n_sh > 1:
        shard_dir = out / "shards"
        atomic_write_json(shard_dir / f"shard-{k}-of-{n_sh}.json", rows)
        have = sorted(shard_dir.glob(f"shard-*-of-{n_sh}.json"))
        if len(have) < n_sh:
            print(
                f"shard {k}/{n_sh} done; the manifest is written when all {n_sh} shards have finished", file=sys.stderr
            )
            return None
        rows = [r for p in have for r in json.loads(p.read_text())]
    manifest = write_manifest(out, info, rows)
    if rows:
        contact_sheet(out, rows, seed=cfg.seed)
    return manifest


def _shard(text: str) -> tuple[int, int]:
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: expected K/N, e.g. 1/4") from None
    if not (n >= 1 and 1 <= k <= n):
        raise argparse.ArgumentTypeError(f"--shard {text!r}: K must be within 1..N (e.g. 1/4 .. 4/4)")
    return k, n


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="render phantom sweeps into a dataset",
        description="Render phantom sweeps into a dataset. A value pins a setting; A:B draws it per sweep.",
    )
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--n", type=int, default=1000, help="number of frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--shard", type=_shard, default=(1, 1), help="K/N: render every N-th sweep starting at K")
    p.add_argument("--frames-per-sweep", type=int, default=40)
    p.add_argument("--frequency-mhz", type=lambda s: parse_range(s, "frequency-mhz"), default=(6.0, 8.5))
    p.add_argument("--dynamic-range-db", type=lambda s: parse_range(s, "dynamic-range-db"), default=(70.0, 95.0))
    p.add_argument("--depth-mm", type=lambda s: parse_range(s, "depth-mm"), default=(35.0, 45.0))
    p.add_argument("--focus-mm", type=lambda s: parse_range(s, "focus-mm"), default=(12.0, 28.0))
    p.add_argument("--gain-db", type=lambda s: parse_range(s, "gain-db"), default=(-8.0, 8.0))
    p.add_argument("--radius-mm", default="4,7.5", help="choices '4,7.5' or a range '2:12'")
    p.add_argument("--tilt-deg", type=lambda s: parse_range(s, "tilt-deg"), default=(0.0, 30.0))
    p.add_argument("--force-n", type=lambda s: parse_range(s, "force-n"), default=(1.0, 15.0))
    p.add_argument("--no-vessel", action="store_true", help="homogeneous phantom (for speckle checks)")
    p.add_argument("--no-vessel-rate", type=float, default=0.05, help="fraction of frames with the vessel out of view")
    p.add_argument(
        "--distractor-rate",
        type=float,
        default=0.3,
        help="fraction of sweeps with a vein beside the target (0: the paper's one-vessel phantom)",
    )
    p.add_argument("--surface", choices=["flat", "cylinder", "mixed"], default="mixed")
    p.add_argument(
        "--scene",
        choices=["phantom", "anatomy", "neck", "mixed"],
        default="phantom",
        help="phantom: the paper's gel phantom; anatomy: in-vivo-like tissue layers and fascia; neck: a transverse "
        "neck (skin, muscle bellies, carotid with a jugular vein beside it); mixed: half phantom, half anatomy",
    )
    p.add_argument(
        "--appearance",
        choices=["none", "scanner"],
        default="none",
        help="scanner: a random scanner look per frame (grey map, speckle filters, screen borders, text; "
        "usseg.appearance); none: as rendered",
    )
    p.add_argument(
        "--lateral-mm",
        type=float,
        default=6.0,
        help="the probe wanders up to this far sideways off the target (default 6 mm: the vessel stays near the "
        "image centre; 12-14 mm also puts it near the image's edge, as in real scans)",
    )
    p.add_argument(
        "--wall-contrast",
        choices=["gel", "tissue"],
        default="gel",
        help="scenes with tissue layers: vessel walls 1-3x as echogenic as the gel (gel: a bright ring in dark "
        "muscle) or 0.5-3x the tissue around them (tissue: ringless vessels in dark muscle, as in vivo)",
    )
    for flag, text in (
        ("lumen-echo-db", "the lumen's clutter in dB of the gel, LO:HI drawn per scene (default -44 dB: a clean, "
         "black lumen; e.g. --lumen-echo-db=-44:-26 adds the haze of real lumens)"),
        ("reverberation-db", "first reverberation between the probe face and the tissue, LO:HI dB below the direct "
         "echo, drawn per scene (default: none; e.g. --reverberation-db=-40:-20 copies the fascia above a vessel "
         "into its lumen)"),
        ("wall-ratio", "with --wall-contrast tissue: every vessel wall's echogenicity over its tissue's, drawn per "
         "vessel (default 0.5:3 for the carotid, 0.5:2 for the jugular, 0.7:3 for small vessels)"),
        ("wall-specular-exponent", "vessel walls' specular echo falls as |cos|^n of the angle to the beam, n drawn "
         "per scene (default 4: the wall shines all round; e.g. 16:64 leaves the sides dark, as in vivo)"),
        ("tgc-compensation", "share of the tissue's round-trip loss the depth gain makes up, drawn per scene "
         "(default 1: all; e.g. 0:0.8 leaves the deep field dark, as sonographers often do)"),
    ):  # fmt: skip
        p.add_argument(f"--{flag}", type=lambda s, f=flag: parse_range(s, f), default=None, metavar="LO:HI", help=text)
    p.add_argument(
        "--fat-lobule-rate",
        type=float,
        default=0.0,
        help="--scene neck: share of sweeps whose subcutaneous fat is dark lobules between thin septa (default 0)",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_cmd)


def _cmd(a) -> int:
    if ":" in a.radius_mm:
        radius, is_range = parse_range(a.radius_mm, "radius-mm"), True
    else:
        radius, is_range = parse_choices(a.radius_mm, "radius-mm"), False
    if a.frames_per_sweep < 1:
        raise UsageError("--frames-per-sweep must be at least 1")
    if a.workers < 1:
        raise UsageError("--workers must be at least 1")
    cfg = SimConfig(
        n=a.n,
        seed=a.seed,
        frames_per_sweep=a.frames_per_sweep,
        frequency_mhz=a.frequency_mhz,
        dynamic_range_db=a.dynamic_range_db,
        depth_mm=a.depth_mm,
        focus_mm=a.focus_mm,
        gain_db=a.gain_db,
        radius_mm=radius,
        radius_is_range=is_range,
        tilt_deg=a.tilt_deg,
        force_n=a.force_n,
        no_vessel=a.no_vessel,
        no_vessel_rate=0.0 if a.no_vessel else a.no_vessel_rate,
        distractor_rate=a.distractor_rate,
        surface=a.surface,
        scene=a.scene,
        appearance=a.appearance,
        wall_contrast=a.wall_contrast,
        lateral_mm=a.lateral_mm,
        lumen_echo_db=a.lumen_echo_db,
        reverberation_db=a.reverberation_db,
        fat_lobule_rate=a.fat_lobule_rate,
        wall_ratio=a.wall_ratio,
        wall_specular_exponent=a.wall_specular_exponent,
        tgc_compensation=a.tgc_compensation,
    )
    m = run(cfg, a.out, workers=a.workers, shard=a.shard, progress=not a.quiet)
    if m is not None:
        c = m["counts"]
        print(
            f"{a.out / MANIFEST_NAME}: {c['frames']} frames ({c['with_vessel']} with vessel), splits {c['by_split']}; "
            f"contact sheet {a.out / 'contact_sheet.png'}"
        )
    return 0
