"""Behaviour of the B-mode simulator that users and the later stages rely on."""

import cv2
import numpy as np
import pytest

from usseg.geometry import axis_angle_matrix, make_transform, probe_rotation
from usseg.phantom import CylinderSurface, Phantom, Reflector, TissueParams, Vessel
from usseg.physics import RAYLEIGH_LOG_STD_DB, RAYLEIGH_SNR, lumen_metrics, speckle_first_order, speckle_size_px
from usseg.settings import AcquisitionSettings
from usseg.simulator import Effects, Simulator, envelope_to_grey, grey_to_envelope

HOMO = TissueParams(density_variation=0.0, pulp_g_per_l=0.0)
ST = AcquisitionSettings()
G = ST.geometry()


def pose(x=0.0, y=0.0, yaw_deg=0.0, rock_deg=0.0, indent=0.0):
    R = axis_angle_matrix([0, 0, 1], np.radians(yaw_deg)) @ probe_rotation([0, 1, 0], [0, 0, -1])
    R = R @ axis_angle_matrix([1, 0, 0], np.radians(rock_deg))
    return make_transform(R, [x, y, -indent])


def homogeneous(**fx):
    return Simulator(Phantom(vessels=(), tissue=HOMO, seed=3), Effects(texture=False, noise=False, **fx))


def env_of(frame, st=ST):
    return grey_to_envelope(frame.image, st)


def corr(a, b):
    a = a - a.mean()
    b = b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_deterministic_and_frozen_in_space():
    sim = Simulator(Phantom.paper(seed=4))
    a = sim.render(pose(y=3.0), ST)
    b = Simulator(Phantom.paper(seed=4)).render(pose(y=3.0), ST)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.mask, b.mask)
    c = Simulator(Phantom.paper(seed=5)).render(pose(y=3.0), ST)
    assert np.array_equal(a.mask, c.mask) and corr(env_of(a)[20:60], env_of(c)[20:60]) < 0.1


def test_speckle_moves_with_the_phantom_in_plane():
    sim = homogeneous()
    shift_px = 12
    a = env_of(sim.render(pose(), ST))
    b = env_of(sim.render(pose(x=-shift_px * G.spacing_x_mm), ST))  # probe x is world -x
    # the same tissue seen 12 columns further left
    assert corr(a[20:200, 40:200], b[20:200, 40 - shift_px : 200 - shift_px]) > 0.5
    assert corr(a[20:200, 40:200], b[20:200, 40:200]) < 0.1


def test_out_of_plane_motion_decorrelates_over_the_slice_thickness():
    sim = homogeneous()
    a = env_of(sim.render(pose(), ST))[20:240]
    cs = [corr(a, env_of(sim.render(pose(y=dy), ST))[20:240]) for dy in (0.15, 0.4, 0.8, 2.0)]
    assert cs[0] > cs[1] > cs[2] > cs[3] and cs[0] > 0.6 and cs[3] < 0.1
    no_slice = Simulator(Phantom(vessels=(), tissue=HOMO, seed=3), Effects(texture=False, noise=False, elevation=False))
    assert corr(env_of(no_slice.render(pose(), ST))[20:240], env_of(no_slice.render(pose(y=0.4), ST))[20:240]) < cs[1]


def test_fully_developed_speckle_statistics():
    sim = homogeneous()
    roi = np.zeros((256, 256), bool)
    roi[30:230, 20:236] = True
    stats = [speckle_first_order(env_of(sim.render(pose(y=4.0 * k), ST)), roi) for k in range(3)]
    snr = np.mean([s["snr"] for s in stats])
    log_std = np.mean([s["log_std_db"] for s in stats])
    assert abs(snr - RAYLEIGH_SNR) < 0.12 and abs(log_std - RAYLEIGH_LOG_STD_DB) < 0.4


def _size(sim, f_mhz, depth_mm, focus_mm=20.0):
    st = AcquisitionSettings(frequency_mhz=f_mhz, focus_mm=focus_mm)
    g = st.geometry()
    v0, v1 = int((depth_mm - 2) / g.spacing_z_mm), int((depth_mm + 2) / g.spacing_z_mm)
    out = [speckle_size_px(env_of(sim.render(pose(y=4.0 * k), st), st)[v0:v1, 20:236]) for k in range(3)]
    return np.mean([o["lateral_fwhm_px"] for o in out]), np.mean([o["axial_fwhm_px"] for o in out])


def test_psf_axial_shrinks_with_frequency_lateral_weak_waist_at_focus():
    sim = homogeneous()
    lat6, ax6 = _size(sim, 6.0, 20)
    lat85, ax85 = _size(sim, 8.5, 20)
    assert ax85 < ax6 and lat85 < lat6 and 1.1 < lat6 / lat85 < 1.5
    lat_far, _ = _size(sim, 7.6, 35)
    lat_near, _ = _size(sim, 7.6, 10)
    lat_f, ax_f = _size(sim, 7.6, 20)
    assert 2.1 < lat_f < 3.0 and 0.8 < ax_f < 1.4  # SIMUS on this grid: 2.3-2.9 and 0.9-1.3 px
    assert 1.0 < lat_far / lat_f < 1.4 and 0.85 < lat_near / lat_f < 1.2  # weak waist, no hour-glass


def test_attenuation_and_tgc():
    st = AcquisitionSettings(frequency_mhz=7.6)
    sim_no_tgc = homogeneous(tgc=False, focal_gain=False)
    e = env_of(sim_no_tgc.render(pose(), st), st)
    db = 20 * np.log10(np.maximum(e, 1e-9))
    rows = db[:, 20:236].mean(axis=1)
    slope = np.polyfit(np.arange(40, 230) * G.spacing_z_mm / 10, rows[40:230], 1)[0]  # dB per cm
    assert slope == pytest.approx(-2 * HOMO.attenuation_db_cm_mhz * 7.6, rel=0.15)
    flat = 20 * np.log10(env_of(homogeneous(focal_gain=False).render(pose(), st), st)[:, 20:236] + 1e-9).mean(axis=1)
    assert np.ptp(flat[30:240].reshape(-1, 10).mean(axis=1)) < 3.0  # 10-row means: TGC flattens the depth trend
    steeper = AcquisitionSettings(tgc_slope_db_per_cm=12.0)
    deep = 20 * np.log10(env_of(homogeneous(focal_gain=False).render(pose(), steeper), steeper)[:, 20:236] + 1e-9).mean(
        axis=1
    )
    assert deep[200:240].mean() - deep[30:70].mean() > 4.0  # over-compensation brightens the depth


def test_log_compression_is_linear_in_db_and_invertible():
    st = AcquisitionSettings(dynamic_range_db=70, gain_db=3.0)
    env = np.logspace(0, 1.5, 100)[None]
    g = envelope_to_grey(env, st)
    assert np.all(np.diff(g.astype(int)) >= 0)
    ok = (g > 0) & (g < 255)
    back = grey_to_envelope(g, st)
    assert np.allclose(20 * np.log10(back[ok]), 20 * np.log10(env[ok]), atol=70 / 255)
    d = np.diff(g[ok].astype(float)) / np.diff(20 * np.log10(env[ok]))
    assert np.isclose(np.median(d), 255 / 70, rtol=0.2)


def vessel_scene(radius=4.0, depth=20.0, **kw):
    v = Vessel.straight((0, -100, -depth), (0, 100, -depth), radius)
    return Phantom(vessels=(v,), tissue=HOMO, seed=2, **kw)


@pytest.mark.parametrize("radius", [4.0, 7.5])
def test_mask_is_the_exact_cross_section(radius):
    sim = Simulator(vessel_scene(radius))
    px = G.spacing_x_mm * G.spacing_z_mm
    for tilt in (0.0, 30.0):
        f = sim.render(pose(yaw_deg=tilt), ST, indentation_mm=0.0)
        analytic = np.pi * radius * radius / np.cos(np.radians(tilt)) / px
        assert abs(f.mask.sum() - analytic) / analytic < 0.01
        vv, uu = np.nonzero(f.mask)
        width_mm = (np.ptp(uu) + 1) * G.spacing_x_mm
        assert width_mm == pytest.approx(2 * radius / np.cos(np.radians(tilt)), abs=2 * G.spacing_x_mm)


def test_aneurysm_cross_sections_follow_the_radius_profile():
    """A radius changing along the vessel is rendered circle by circle: the area at every
    position matches the radius there (a closest-segment search by rho instead of distance
    once dropped whole frames next to the bulge and widened it)."""
    v = Vessel.straight((0, -100, -24.0), (0, 100, -24.0), 7.5, n_points=401).with_aneurysm(0.5, 20.0, 2.0)
    sim = Simulator(Phantom(vessels=(v,), tissue=HOMO, seed=2))
    px = G.spacing_x_mm * G.spacing_z_mm
    for y in (-31.0, -19.0, -16.0, -5.0, 0.0, 8.0):
        T = make_transform(probe_rotation([0, 1, 0], [0, 0, -1]), np.array([0.0, y, 0.0]))
        r = float(np.interp(y + 100.0, v.arclength_mm, v.radii))
        analytic = np.pi * r * r / px
        area = sim.render(T, ST, indentation_mm=0.0).mask.sum()
        assert abs(area - analytic) / analytic < 0.01, (y, r, area, analytic)


def test_probe_force_flattens_the_vessel():
    sim = Simulator(vessel_scene(7.5, depth=18.0))
    ratios = []
    for indent in (0.0, 3.0, 6.0):
        m = sim.render(pose(indent=indent), ST).mask
        vv, uu = np.nonzero(m)
        ratios.append((np.ptp(vv) + 1) * G.spacing_z_mm / ((np.ptp(uu) + 1) * G.spacing_x_mm))
    assert ratios[0] == pytest.approx(1.0, abs=0.03) and ratios[0] > ratios[1] > ratios[2]
    assert ratios[2] < 0.85


def test_lumen_contrast_enhancement_and_wall_anisotropy():
    out = {}
    for r in (4.0, 7.5):
        sim = Simulator(vessel_scene(r), Effects(texture=False))
        ms = [
            lumen_metrics(
                sim.render(pose(y=4.0 * k), ST, indentation_mm=0).image,
                sim.render(pose(y=4.0 * k), ST, indentation_mm=0).mask,
                88.0,
                G.pixel_spacing_mm,
            )
            for k in range(2)
        ]
        out[r] = {k: np.mean([m[k] for m in ms]) for k in ms[0]}
    small, big = out[4.0], out[7.5]
    assert -60 < small["contrast_db"] < -25 and small["gcnr"] > 0.9
    assert 2 < small["posterior_enhancement_db"] < 10 and 4 < big["posterior_enhancement_db"] < 18
    assert 1.3 < big["posterior_enhancement_db"] / small["posterior_enhancement_db"] < 2.4
    assert small["wall_proximal_distal_db"] > 3 and small["wall_proximal_distal_db"] > small["wall_lateral_db"] + 3
    # switching the effects off removes them
    sim = Simulator(vessel_scene(7.5), Effects(texture=False, enhancement=False, specular=False))
    f = sim.render(pose(), ST, indentation_mm=0)
    m = lumen_metrics(f.image, f.mask, 88.0, G.pixel_spacing_mm)
    assert (
        abs(m["posterior_enhancement_db"]) < 2.5 and m["wall_proximal_distal_db"] < big["wall_proximal_distal_db"] - 6
    )


def test_wall_specular_exponent_darkens_the_walls_sides_not_its_top():
    """A sharper specular lobe (|cos|^32 instead of ^4) leaves the wall facing the beam as bright and removes
    the rim where the wall is 30-60 deg off the beam; the lumen mask does not change."""
    from dataclasses import replace

    def rim(n):
        v = replace(
            Vessel.straight((0, -100, -20.0), (0, 100, -20.0), 6.0), wall_echogenicity=1.0, wall_specular_exponent=n
        )
        f = Simulator(Phantom(vessels=(v,), tissue=HOMO, seed=2), Effects(texture=False)).render(pose(), ST, 0.0)
        m = f.mask.astype(np.uint8)
        band = (cv2.dilate(m, np.ones((3, 3), np.uint8)) > 0) & (m == 0)  # the first pixels outside
        vv, uu = np.nonzero(m)
        yy, xx = np.mgrid[: m.shape[0], : m.shape[1]]
        off_beam = np.degrees(np.arctan2(np.abs(xx - uu.mean()), np.abs(yy - vv.mean())))  # 0: above or below
        grey = f.image.astype(float)
        return (
            grey[band & (off_beam < 15) & (yy < vv.mean())].mean(),
            grey[band & (off_beam > 30) & (off_beam < 60)].mean(),
            m,
        )

    top4, side4, m4 = rim(4.0)
    top32, side32, m32 = rim(32.0)
    assert np.array_equal(m4, m32)
    assert abs(top32 - top4) < 0.1 * top4  # the wall facing the beam: the same specular echo
    assert side32 < side4 - 15  # the sides: the rim is gone


def test_bubble_casts_a_shadow():
    ph = Phantom(vessels=(), tissue=HOMO, reflectors=(Reflector((0.0, 0.0, -10.0), 1.0),), seed=1)
    st = ST
    db = 20 * np.log10(env_of(Simulator(ph, Effects(texture=False)).render(pose(), st), st) + 1e-9)
    below = db[100:200, 122:134].mean()
    beside = db[100:200, 30:60].mean()
    assert below < beside - 10
    db_off = 20 * np.log10(env_of(Simulator(ph, Effects(texture=False, shadowing=False)).render(pose(), st), st) + 1e-9)
    assert db_off[100:200, 122:134].mean() > below + 8


def test_distractor_is_not_in_the_target_mask_and_curved_surface_couples_partially():
    target = Vessel.straight((0, -100, -18), (0, 100, -18), 5.0, name="target")
    vein = Vessel.straight((12, -100, -14), (12, 100, -14), 3.0, name="vein", is_target=False)
    f = Simulator(Phantom(vessels=(target, vein), seed=1)).render(pose(), ST)
    assert f.vessel_masks["vein"].any() and not (f.mask & f.vessel_masks["vein"]).any()
    arm = Phantom(vessels=(target,), surface=CylinderSurface(radius_mm=30.0), seed=1)
    g = Simulator(arm).render(pose(indent=1.0), ST)
    assert 0.2 < g.info["coupled_fraction"] < 0.9
    assert g.image[:, :10].mean() < 0.3 * g.image[:, 118:138].mean()  # the array's edges hang in air: noise only


def test_effects_switch_off():
    plain = Simulator(
        vessel_scene(), Effects(speckle=False, texture=False, noise=False, specular=False, shadowing=False)
    )
    f = plain.render(pose(), ST, indentation_mm=0)
    tissue = f.image[30:60, 20:80]
    assert tissue.std() < 3.0  # no speckle: smooth grey


def test_invalid_pose_and_settings():
    sim = Simulator(vessel_scene())
    bad = pose()
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        sim.render(bad, ST)
    with pytest.raises(ValueError, match="focus"):
        sim.render(pose(), AcquisitionSettings(focus_mm=80))
