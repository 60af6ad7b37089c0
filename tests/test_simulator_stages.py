"""The simulator's stages on their own (geometry, scatter, PSF, attenuation/gain, masks)
and the per-region texture parameters the in-vivo scenes use."""

from dataclasses import replace

import numpy as np
import pytest

from usseg.geometry import axis_angle_matrix, make_transform, probe_rotation
from usseg.phantom import Layer, Phantom, TissueParams, Vessel
from usseg.physics import edge_profile, speckle_first_order
from usseg.settings import AcquisitionSettings, SettingsError
from usseg.sim_kernels import ScatterField
from usseg.simulator import Effects, Simulator, axial_fwhm_mm, grey_to_envelope, lateral_fwhm_mm

HOMO = TissueParams(density_variation=0.0, pulp_g_per_l=0.0)
ST = AcquisitionSettings()
G = ST.geometry()
WALL_LESS = {"wall_thickness_mm": 0.01, "wall_echogenicity": 1.0, "wall_reflectivity": 0.0}


def pose(x=0.0, y=0.0, yaw_deg=0.0, indent=0.0):
    R = axis_angle_matrix([0, 0, 1], np.radians(yaw_deg)) @ probe_rotation([0, 1, 0], [0, 0, -1])
    return make_transform(R, [x, y, -indent])


def tube(radius=4.0, depth=20.0, **kw):
    return Vessel.straight((0, -100, -depth), (0, 100, -depth), radius, **kw)


def rows_cols(depth_mm, x_mm):
    return int(depth_mm / G.spacing_z_mm), int((x_mm + G.array_length_mm / 2) / G.spacing_x_mm)


def test_geometry_stage_indentation_flattening_and_boxes():
    vein = tube(5.0, 15.0, compliance=3.0, name="vein")
    sim = Simulator(Phantom(vessels=(vein,), tissue=HOMO, seed=1))
    fg = sim.frame_geometry(pose(indent=3.0), ST)
    assert np.allclose(fg.indentation.col_mm, 3.0) and fg.mean_indent_mm == pytest.approx(3.0)
    assert fg.coupled.all() and fg.vessels.n_vessels == 1
    assert fg.vessels.flat[0] == pytest.approx(1.5 * 3.0 * 3.0 / HOMO.compression_depth_mm)
    u0, u1, v0, v1 = fg.vessels.box[0]
    m = sim.lumen_masks(sim.scatter_field(fg), fg)["vein"]
    vv, uu = np.nonzero(m)
    assert u0 <= uu.min() and uu.max() <= u1 and v0 <= vv.min() and vv.max() <= v1
    far = sim.frame_geometry(pose(x=80.0), ST)  # the plane misses the vessel: empty box, no segments
    assert far.vessels.box[0, 0] > far.vessels.box[0, 1] and far.vessels.seg_hi[0] == 0
    with pytest.raises(SettingsError, match="NaN"):
        sim.frame_geometry(np.full((4, 4), np.nan), ST)


def test_scatter_stage_lumen_fluid_and_soft_edge():
    sim = Simulator(Phantom(vessels=(tube(4.0, **WALL_LESS),), tissue=HOMO, seed=2), Effects(texture=False))
    fg = sim.frame_geometry(pose(), ST)
    f = sim.scatter_field(fg)
    inten = f.re.astype(float) ** 2 + f.im.astype(float) ** 2
    lumen = f.rho[0] < 0.7
    tissue = (f.rho[0] > 1.6) & (f.inside > 0)
    assert np.mean(inten[lumen]) / np.mean(inten[tissue]) == pytest.approx(HOMO.lumen_echogenicity**2, rel=0.3)
    assert np.allclose(f.alpha[lumen], 0.002) and np.allclose(f.alpha[tissue], HOMO.attenuation_db_cm_mhz)
    # pixels just inside the boundary still hold part of the tissue's echo (partial volume over the
    # sub-pixel PSF and the pixel's cell); a hard step would leave them at the lumen's level
    r_px = 4.0 / G.spacing_z_mm
    just_in = (f.rho[0] > 1 - 0.5 / r_px) & (f.rho[0] < 1.0)
    assert 0.05 < np.mean(inten[just_in]) / np.mean(inten[tissue]) < 0.6


def test_reverberation_shows_the_echo_of_half_the_depth_at_its_level():
    """A bright line at 8 mm reappears at 16 mm, the set number of dB below it after TGC (up to the focal gain
    between the two depths), and nowhere else; without ``reverberation_db`` the power is untouched."""
    sim = Simulator(Phantom(tissue=replace(HOMO, reverberation_db=-30.0), seed=2))
    fg = sim.frame_geometry(pose(), ST)
    _, row_amp, row_gain = sim.attenuation_and_gain(sim.scatter_field(fg), fg)
    v_line, _ = rows_cols(8.0, 0.0)
    power = np.zeros((G.height_px, G.width_px), np.float32)
    power[v_line] = 1e4
    out = sim.add_reverberation(power, fg, row_amp, row_gain)
    extra = (out - power).sum(axis=1)
    v_copy = int(np.argmax(extra))
    assert abs(fg.z_rows_mm[v_copy] - 2.0 * fg.z_rows_mm[v_line]) <= 1.5 * G.spacing_z_mm
    level_db = 10 * np.log10(extra[v_copy] / power[v_line].sum())
    assert -33.5 < level_db < -26.5
    assert extra[: v_copy - 4].max() == 0.0 and extra[v_copy + 5 :].max() == 0.0
    plain = Simulator(Phantom(tissue=HOMO, seed=2))
    assert plain.add_reverberation(power, fg, row_amp, row_gain) is power


def test_scatter_stage_partial_volume_across_the_slice_blurs_oblique_edges():
    """A vessel crossing the slice obliquely has a soft lateral edge over the slice thickness x tan(angle)."""
    sim = Simulator(Phantom(vessels=(tube(4.0, **WALL_LESS),), tissue=HOMO, seed=2), Effects(texture=False))

    def transition_px(yaw):
        fs = [sim.scatter_field(sim.frame_geometry(pose(y=2.0 * k, yaw_deg=yaw), ST)) for k in range(8)]
        inten = np.mean([f.re.astype(float) ** 2 + f.im.astype(float) ** 2 for f in fs], axis=0)
        v, u = rows_cols(20.0, 0.0)
        prof = inten[v - 8 : v + 9].mean(axis=0)
        tissue = np.median(prof[:30])
        left = prof[: u + 1][::-1] / tissue  # from the lumen centre outwards, to the left
        return int(np.argmax(left > 0.8)) - int(np.argmax(left > 0.2))

    straight, oblique = transition_px(0.0), transition_px(50.0)
    assert straight <= 2 and oblique >= straight + 2


def test_psf_stage_point_response_matches_the_model():
    sim = Simulator(Phantom(vessels=(), tissue=HOMO, seed=1))
    fg = sim.frame_geometry(pose(), ST)
    H, W = G.height_px, G.width_px
    re = np.zeros((H, W), np.float32)
    v0, u0 = rows_cols(20.0, 0.0)
    re[v0, u0] = 1.0
    z = np.zeros((H, W), np.float32)
    field = ScatterField(re, z.copy(), z.copy(), z.copy(), np.ones((1, H, W), np.float32), np.ones((H, W), np.uint8))
    out_re, out_im = sim.apply_psf(field, fg)
    assert np.abs(out_im).max() == 0.0
    assert np.sum(out_re.astype(float) ** 2) == pytest.approx(1.0, rel=1e-3)  # unit energy

    def fwhm(p):
        above = np.nonzero(p >= 0.5 * p.max())[0]
        return above.max() - above.min() + 1

    lat_px = fwhm(out_re[v0]) * G.spacing_x_mm
    assert lat_px == pytest.approx(float(lateral_fwhm_mm(ST.frequency_mhz, 20.0, ST.focus_mm)), abs=G.spacing_x_mm)
    assert fwhm(out_re[:, u0]) * G.spacing_z_mm <= axial_fwhm_mm(ST.frequency_mhz) + G.spacing_z_mm


def test_attenuation_stage_nominal_loss_and_enhancement_below_fluid():
    st = AcquisitionSettings(frequency_mhz=7.6)
    sim = Simulator(Phantom(vessels=(tube(4.0),), tissue=HOMO, seed=1), Effects(texture=False))
    fg = sim.frame_geometry(pose(), st)
    att, row_amp, row_gain = sim.attenuation_and_gain(sim.scatter_field(fg), fg)
    z_cm = (np.arange(G.height_px) + 1) * G.spacing_z_mm / 10
    nominal = -2 * HOMO.attenuation_db_cm_mhz * 7.6 * z_cm
    assert np.allclose(20 * np.log10(row_amp), nominal, atol=1e-3)
    v_top, u_c = rows_cols(14.0, 0.0)
    v_below, _ = rows_cols(27.0, 0.0)
    assert att[v_top, u_c] == pytest.approx(1.0, abs=1e-4) and att[v_top, 10] == pytest.approx(1.0, abs=1e-4)
    pae_db = 20 * np.log10(att[v_below, u_c])  # 8 mm of fluid instead of tissue
    assert pae_db == pytest.approx(2 * (HOMO.attenuation_db_cm_mhz - 0.002) * 7.6 * 0.8, rel=0.15)
    assert att[v_below, 10] == pytest.approx(1.0, abs=1e-3)  # beside the vessel: nominal
    # TGC (default slope) compensates the nominal loss; focal gain peaks at the focus
    assert np.allclose(20 * np.log10(row_gain * row_amp)[150:], 0.0, atol=3.1)


@pytest.mark.parametrize("yaw", [0.0, 35.0])
def test_mask_stage_is_the_exact_cross_section(yaw):
    sim = Simulator(Phantom(vessels=(tube(5.0),), tissue=HOMO, seed=1))
    fg = sim.frame_geometry(pose(yaw_deg=yaw), ST, indentation_mm=0.0)
    field = sim.scatter_field(fg)
    m = sim.lumen_masks(field, fg)["vessel"]
    analytic = np.pi * 25.0 / np.cos(np.radians(yaw)) / (G.spacing_x_mm * G.spacing_z_mm)
    assert abs(m.sum() - analytic) / analytic < 0.01
    centre_inside = field.rho[0] < 1.0  # the supersampled mask differs only at the boundary
    assert np.sum(m != centre_inside) < 0.02 * analytic


def _stats(sim, st=ST, n=4, depth=(8.0, 36.0)):
    v0, v1 = int(depth[0] / G.spacing_z_mm), int(depth[1] / G.spacing_z_mm)
    out = []
    for k in range(n):
        e = grey_to_envelope(sim.render(pose(y=5.0 * k), st).image, st)
        roi = np.zeros(e.shape, bool)
        roi[v0:v1, 20:236] = True
        out.append(speckle_first_order(e, roi))
    return {key: float(np.mean([o[key] for o in out])) for key in out[0]}, e


def test_sparse_scatterers_are_pre_rayleigh_and_keep_the_mean():
    fx = Effects(texture=False, noise=False)
    dense, e_dense = _stats(Simulator(Phantom(tissue=HOMO, seed=4), fx))
    sparse, e_sparse = _stats(Simulator(Phantom(tissue=replace(HOMO, scatterer_density=0.04), seed=4), fx))
    assert 0.85 < dense["nakagami_m"] < 1.15 and sparse["nakagami_m"] < dense["nakagami_m"] - 0.15
    ratio_db = 10 * np.log10(np.mean(e_sparse[50:230] ** 2) / np.mean(e_dense[50:230] ** 2))
    assert abs(ratio_db) < 1.5
    with pytest.raises(SettingsError, match="density"):
        Simulator(Phantom(tissue=replace(HOMO, scatterer_density=0.0)))


def test_striation_bands_follow_the_period_and_stay_in_their_layer():
    muscle = Layer(depth_mm=14.0, amplitude_mm=0.0, striation_below=2.5, striation_period_mm=1.2, reflectivity=0.0)
    ph = Phantom(tissue=HOMO, layers=(muscle,), seed=3)
    env = grey_to_envelope(Simulator(ph, Effects(noise=False)).render(pose(), ST).image, ST)
    v_mus, v_gel = rows_cols(26.0, 0.0)[0], rows_cols(6.0, 0.0)[0]
    prof = np.log(env[v_mus - 60 : v_mus + 40, 30:226] ** 2).mean(axis=1)  # horizontal bands: depth profile
    prof = prof - prof.mean()
    ac = np.correlate(prof, prof, "full")[len(prof) - 1 :]
    lag = int(np.argmax(ac[4:15])) + 4
    assert lag * G.spacing_z_mm == pytest.approx(1.2, abs=G.spacing_z_mm)
    above = np.log(env[v_gel - 20 : v_gel + 20, 30:226] ** 2).mean(axis=1)
    assert np.std(above) < 0.5 * np.std(prof)
    assert ac[lag] > 0.3 * ac[0]


def test_default_texture_parameters_keep_the_frame():
    base = Phantom.paper(seed=6)
    explicit = replace(base, tissue=replace(base.tissue, scatterer_density=1.0, striation=0.0, striation_period_mm=2.0))
    a = Simulator(base).render(pose(y=2.0), ST).image
    b = Simulator(explicit).render(pose(y=2.0), ST).image
    assert np.array_equal(a, b)


def test_wall_less_lumen_edge_rises_over_the_psf_width():
    """SIMUS on this grid (7.6 MHz, r = 4 mm): 10-90 % rise 3.1 px laterally, 1.6 px axially."""
    sim = Simulator(Phantom(vessels=(tube(4.0, **WALL_LESS),), tissue=HOMO, seed=7), Effects(texture=False))
    envs, masks = [], []
    for k in range(4):
        fr = sim.render(pose(y=4.0 * k + 1.0), ST, indentation_mm=0.0)
        envs.append(grey_to_envelope(fr.image, ST))
        masks.append(fr.mask)
    e = edge_profile(envs, masks, G.pixel_spacing_mm, lateral_above_equator=True)
    assert 2.2 < e["lateral_width_px"] < 4.5 and 1.1 < e["axial_width_px"] < 2.5
    assert abs(e["lateral_r0_mm"] - 4.0) < 0.3 and abs(e["axial_r0_mm"] - 4.0) < 0.3


def test_default_gel_pulp_speckle_is_mildly_pre_rayleigh():
    stats, _ = _stats(Simulator(Phantom(seed=11)), n=3, depth=(4.0, 38.0))
    assert 1.75 < stats["snr"] < 2.05 and 0.75 < stats["nakagami_m"] < 1.15


def test_layer_attenuation_darkens_what_lies_below():
    """A more attenuating layer (e.g. muscle under fat) loses 2 alpha f per cm more below it;
    TGC compensates only the tissue's nominal loss."""
    st = AcquisitionSettings(frequency_mhz=7.6)
    flat = dict(depth_mm=10.0, amplitude_mm=0.0, reflectivity=0.0)
    fx = Effects(texture=False, noise=False, focal_gain=False)
    plain = Simulator(Phantom(tissue=HOMO, layers=(Layer(**flat),), seed=3), fx)
    lossy = Simulator(Phantom(tissue=HOMO, layers=(Layer(**flat, attenuation_db_cm_mhz_below=1.0),), seed=3), fx)
    a = 20 * np.log10(grey_to_envelope(plain.render(pose(), st).image, st)[:, 20:236] + 1e-9).mean(axis=1)
    b = 20 * np.log10(grey_to_envelope(lossy.render(pose(), st).image, st)[:, 20:236] + 1e-9).mean(axis=1)
    v10, v30 = rows_cols(10.0, 0.0)[0], rows_cols(30.0, 0.0)[0]
    assert abs(np.mean(b[20 : v10 - 5] - a[20 : v10 - 5])) < 0.5  # above the layer: unchanged
    extra_db = np.mean(a[v30 - 5 : v30 + 5] - b[v30 - 5 : v30 + 5])  # 20 mm of 1.0 instead of 0.5
    assert extra_db == pytest.approx(2 * 0.5 * 7.6 * 2.0, rel=0.2)
