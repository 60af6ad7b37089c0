"""The transverse-neck scene (carotid, jugular vein beside it, skin and muscle layers) and simulate's
--scene neck --appearance scanner."""

import json
from dataclasses import replace

import cv2
import numpy as np

from usseg.data_tools.simulate import SimConfig, plan_sweep


def test_neck_sweeps_put_a_larger_compressible_jugular_beside_the_carotid():
    cfg = SimConfig(n=400, scene="neck", radius_mm=(2.5, 5.5), radius_is_range=True, frames_per_sweep=1)
    with_jugular = 0
    for k in range(60):
        phantom, settings, _, radius = plan_sweep(cfg, k)
        carotid = phantom.vessels[0]
        assert carotid.is_target and [v.is_target for v in phantom.vessels[1:]] == [False] * (len(phantom.vessels) - 1)
        layers = phantom.layers
        assert layers[0].depth_mm < 2.0 and layers[0].reflectivity >= 0.12  # the skin line
        assert all(a.depth_mm < b.depth_mm for a, b in zip(layers, layers[1:]))
        c = carotid.points[0]
        for v in phantom.vessels[1:]:
            p, r = v.points[0], float(v.radii[0])
            # never overlapping the carotid, even flattened and widened by the probe (+35 %)
            assert np.hypot(p[0] - c[0], p[2] - c[2]) > radius + r
            if v.name == "jugular":
                with_jugular += 1
                assert r >= min(radius, 9.0) - 1e-9 and v.compliance > 3 * carotid.compliance
                assert abs(p[0] - c[0]) >= radius + 1.35 * r
    assert 0.7 < with_jugular / 60 <= 1.0


def test_simulate_neck_with_scanner_looks_is_seeded(tmp_path, data_cli):
    args = ["simulate", "--n", "4", "--frames-per-sweep", "2", "--scene", "neck", "--appearance", "scanner", "--quiet"]
    assert data_cli([*args, "--out", tmp_path / "a"]) == 0
    assert data_cli([*args, "--out", tmp_path / "b"]) == 0
    rows = json.loads((tmp_path / "a" / "dataset.json").read_text())["frames"]
    assert {r["scene"] for r in rows} == {"neck"} and all("tissue_grey" in r["appearance"] for r in rows)
    looks = {json.dumps(r["appearance"], sort_keys=True) for r in rows}
    assert len(looks) == 4  # a new look per frame
    for r in rows:
        for sub in ("images", "masks"):
            a = cv2.imread(str(tmp_path / "a" / sub / f"{r['name']}.png"), cv2.IMREAD_GRAYSCALE)
            b = cv2.imread(str(tmp_path / "b" / sub / f"{r['name']}.png"), cv2.IMREAD_GRAYSCALE)
            assert np.array_equal(a, b)


def test_region_echogenicity_is_that_below_the_last_sheet_above_the_point():
    from usseg.phantom import Layer, region_echogenicity

    flat = (Layer(depth_mm=2.0, amplitude_mm=0.0, echogenicity_below=0.4),
            Layer(depth_mm=10.0, amplitude_mm=0.0, echogenicity_below=0.1))  # fmt: skip
    assert region_echogenicity(flat, 0.0, 0.0, -1.0) == 1.0  # above every layer: the gel
    assert region_echogenicity(flat, 0.0, 0.0, -5.0) == 0.4
    assert region_echogenicity(flat, 0.0, 0.0, -12.0) == 0.1
    tilted = (Layer(depth_mm=10.0, amplitude_mm=0.0, slope_x=0.5, echogenicity_below=0.2),)  # z = -10 + x / 2
    assert region_echogenicity(tilted, 10.0, 0.0, -7.0) == 0.2 and region_echogenicity(tilted, -10.0, 0.0, -7.0) == 1.0


def test_tissue_wall_contrast_changes_only_the_walls():
    from dataclasses import replace

    from usseg.phantom import region_echogenicity

    ratios = []
    for (a, sa, pa), (b, sb, pb) in paired_plans(replace(NECK_RANGES, wall_contrast="tissue"), sweeps=10):
        assert sa == sb and repr(pa) == repr(pb) and a.layers == b.layers  # same scene, same probe path
        for va, vb in zip(a.vessels, b.vessels, strict=True):
            assert repr(replace(vb, wall_echogenicity=va.wall_echogenicity)) == repr(va)
            x, y, z = vb.points[len(vb.points) // 2]
            ratios.append((vb.name, vb.wall_echogenicity / region_echogenicity(b.layers, x, y, z)))
        assert 1.0 <= a.vessels[0].wall_echogenicity <= 2.5  # the gel-relative default: a bright ring in muscle
    carotid = [r for name, r in ratios if name == "target"]
    assert all(0.5 <= r <= 3.0 for r in carotid) and min(carotid) < 1.0  # some ringless: no brighter than tissue
    assert all(0.5 <= r <= 3.0 for _, r in ratios)


def test_simulate_records_the_wall_contrast(tmp_path, data_cli):
    args = ["simulate", "--n", "2", "--frames-per-sweep", "2", "--scene", "neck", "--wall-contrast", "tissue"]
    assert data_cli([*args, "--quiet", "--out", tmp_path / "a"]) == 0
    manifest = json.loads((tmp_path / "a" / "dataset.json").read_text())
    assert manifest["generator"]["config"]["wall_contrast"] == "tissue"


def test_lateral_mm_moves_the_target_towards_the_image_edges():
    from dataclasses import replace

    cfg = SimConfig(n=240, scene="neck", radius_mm=(2.5, 5.5), radius_is_range=True, frames_per_sweep=8, seed=5)

    def offsets(c):  # the target's axis across the image (mm from the array centre) in every frame with it
        out = []
        for k in range(30):
            phantom, _, poses, _ = plan_sweep(c, k)
            target = phantom.vessels[0]
            for p in poses:
                if not p["absent"]:
                    T = np.asarray(p["T"])
                    _, s, _, _ = target.closest(T[:3, 3][None])
                    out.append(float(T[:3, 0] @ (target.point_at(float(s[0])) - T[:3, 3])))
        return np.abs(out)

    near, wide = offsets(cfg), offsets(replace(cfg, lateral_mm=13.0))
    assert near.max() < 7.0  # the default keeps the carotid near the middle (the +-6 mm walk)
    assert np.percentile(wide, 90) > 9.0 and 12.0 < wide.max() < 18.75  # beside the edge of the 37.5 mm array too
    a, _, pa, _ = plan_sweep(cfg, 3)
    b, _, pb, _ = plan_sweep(replace(cfg, lateral_mm=13.0), 3)
    assert repr(a) == repr(b) and [p["force_n"] for p in pa] == [p["force_n"] for p in pb]  # only the path moves


def test_lateral_mm_out_of_range_is_refused(tmp_path, data_cli, capsys):
    assert data_cli(["simulate", "--n", "2", "--lateral-mm", "25", "--out", tmp_path / "x", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--lateral-mm 25" in err[0] and not (tmp_path / "x").exists()


def test_lumen_echo_changes_only_the_lumen_and_shows_in_the_image(tmp_path, data_cli):
    """Lumen haze changes nothing but the lumen; it and reverberation both brighten the rendered lumen."""
    clean = SimConfig(n=80, scene="neck", radius_mm=(2.5, 5.5), radius_is_range=True, frames_per_sweep=8, seed=3)
    hazy = replace(clean, lumen_echo_db=(-40.0, -26.0))
    drawn = []
    for k in range(10):
        a, sa, pa, _ = plan_sweep(clean, k)
        b, sb, pb, _ = plan_sweep(hazy, k)
        assert sa == sb and repr(pa) == repr(pb) and a.vessels == b.vessels and a.layers == b.layers
        assert repr(replace(b.tissue, lumen_echogenicity=a.tissue.lumen_echogenicity)) == repr(a.tissue)
        assert a.tissue.lumen_echogenicity == 0.006  # the default lumen is untouched
        drawn.append(20 * np.log10(b.tissue.lumen_echogenicity))
    assert min(drawn) >= -40.0 - 1e-9 and max(drawn) <= -26.0 + 1e-9 and np.ptp(drawn) > 3.0

    def lumen_grey(extra):  # mean grey inside the lumen over the frames with a vessel
        out = tmp_path / ("x" + "".join(extra))
        args = ["simulate", "--n", "4", "--frames-per-sweep", "2", "--scene", "neck", "--no-vessel-rate", "0"]
        assert data_cli([*args, *extra, "--quiet", "--out", out]) == 0
        vals = []
        for r in json.loads((out / "dataset.json").read_text())["frames"]:
            img = cv2.imread(str(out / "images" / f"{r['name']}.png"), cv2.IMREAD_GRAYSCALE)
            mask = cv2.imread(str(out / "masks" / f"{r['name']}.png"), cv2.IMREAD_GRAYSCALE) > 0
            if mask.sum() > 50:
                vals.append(img[cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0].mean())
        return float(np.mean(vals))

    assert lumen_grey(["--lumen-echo-db=-20:-20"]) > lumen_grey([]) + 5.0
    assert lumen_grey(["--reverberation-db=-20:-20"]) > lumen_grey([]) + 5.0


NECK_RANGES = SimConfig(n=80, scene="neck", radius_mm=(2.5, 5.5), radius_is_range=True, frames_per_sweep=8, seed=3)


def paired_plans(changed: SimConfig, base: SimConfig = NECK_RANGES, sweeps: int = 8):
    """(phantom, settings, poses) of each sweep planned with ``base`` and with ``changed``, side by side."""
    for k in range(sweeps):
        yield plan_sweep(base, k)[:3], plan_sweep(changed, k)[:3]


def test_fat_lobules_darken_the_fat_and_add_septa_above_the_muscle():
    from usseg.phantom import region_echogenicity

    checked = 0
    for (a, sa, pa), (b, sb, pb) in paired_plans(replace(NECK_RANGES, fat_lobule_rate=1.0)):
        assert sa == sb and repr(pa) == repr(pb) and a.vessels == b.vessels and a.tissue == b.tissue
        n_septa = len(b.layers) - len(a.layers)
        assert 1 <= n_septa <= 3 and b.layers[1 + n_septa :] == a.layers[1:]  # the muscle and below: unchanged
        skin, first_muscle = a.layers[0], a.layers[1]
        assert replace(b.layers[0], echogenicity_below=skin.echogenicity_below) == skin
        for sep in b.layers[1 : 1 + n_septa]:
            assert skin.depth_mm + skin.thickness_mm < sep.depth_mm < first_muscle.depth_mm
        x, y = b.vessels[0].points[0][:2]
        fat_z = -(skin.depth_mm + skin.thickness_mm + 0.2 + skin.amplitude_mm)  # just below the skin line
        if fat_z > float(first_muscle.height_mm(x, y)) and all(fat_z > float(s.height_mm(x, y)) for s in b.layers[1:]):
            assert region_echogenicity(b.layers, x, y, fat_z) <= 0.12 < region_echogenicity(a.layers, x, y, fat_z)
            checked += 1
    assert checked >= 3


def test_lumen_fat_and_reverberation_options_out_of_range_are_one_line(tmp_path, data_cli, capsys):
    rc = data_cli(["simulate", "--n", "2", "--lumen-echo-db=-10:-3", "--quiet", "--out", tmp_path / "a"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--lumen-echo-db" in err[0]
    assert not (tmp_path / "a").exists() or not any((tmp_path / "a").iterdir())
    rc = data_cli(["simulate", "--n", "2", "--fat-lobule-rate", "1.5", "--quiet", "--out", tmp_path / "d"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--fat-lobule-rate 1.5" in err[0]
    assert not (tmp_path / "d").exists() or not any((tmp_path / "d").iterdir())
    rc = data_cli(["simulate", "--n", "2", "--reverberation-db=-30:-5", "--quiet", "--out", tmp_path / "c"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--reverberation-db -30:-5" in err[0]
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").iterdir())


def test_wall_specular_exponent_changes_only_the_walls_lobe_and_is_checked(tmp_path, data_cli, capsys):
    """--wall-specular-exponent draws one n per scene from its own stream: the scene, the probe path and every
    other wall property stay as they were; out-of-range values are one line before anything is written."""
    drawn = []
    for (a, sa, pa), (b, sb, pb) in paired_plans(replace(NECK_RANGES, wall_specular_exponent=(16.0, 64.0))):
        assert sa == sb and repr(pa) == repr(pb) and a.layers == b.layers and a.tissue == b.tissue
        assert [replace(v, wall_specular_exponent=4.0) for v in b.vessels] == list(a.vessels)
        assert {v.wall_specular_exponent for v in a.vessels} == {4.0}
        assert len({v.wall_specular_exponent for v in b.vessels}) == 1  # one lobe per scene
        drawn.append(b.vessels[0].wall_specular_exponent)
    assert 16.0 <= min(drawn) and max(drawn) <= 64.0 and np.ptp(drawn) > 5.0
    args = ["simulate", "--n", "2", "--scene", "neck", "--quiet"]
    for bad in (["--wall-specular-exponent", "0.5:4"], ["--wall-ratio", "0.2:1"]):  # wall ratio needs tissue walls
        assert data_cli([*args, *bad, "--out", tmp_path / "x"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and bad[0] in err[0] and not (tmp_path / "x").exists()


def test_tgc_compensation_lowers_only_the_depth_gain_and_is_checked(tmp_path, data_cli, capsys):
    """--tgc-compensation draws per scene the share of the tissue's round-trip loss the TGC makes up (the
    simulator's default, None, makes up all of it): the scene and the probe path stay as they were."""
    shares = []
    for (a, sa, pa), (b, sb, pb) in paired_plans(replace(NECK_RANGES, tgc_compensation=(0.2, 0.7))):
        assert a == b and repr(pa) == repr(pb) and sa.tgc_slope_db_per_cm is None
        assert replace(sb, tgc_slope_db_per_cm=None) == sa
        shares.append(sb.tgc_slope_db_per_cm / (2.0 * b.tissue.attenuation_db_cm_mhz * sb.frequency_mhz))
    assert 0.2 - 1e-3 <= min(shares) and max(shares) <= 0.7 + 1e-3 and np.ptp(shares) > 0.1
    full = replace(NECK_RANGES, frequency_mhz=(14.0, 15.0), tgc_compensation=(1.0, 1.0))  # the steepest in-vivo slopes
    for k in range(30):  # the renderer validates the settings; what auto would give must pass
        plan_sweep(full, k)[1].validate()
    assert data_cli(["simulate", "--n", "2", "--tgc-compensation", "0.5:1.5", "--quiet", "--out", tmp_path / "x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tgc-compensation 0.5:1.5" in err[0] and not (tmp_path / "x").exists()


def test_wall_ratio_sets_every_walls_contrast_to_its_tissue():
    from usseg.phantom import region_echogenicity

    base = replace(NECK_RANGES, wall_contrast="tissue")
    for (a, _, pa), (b, _, pb) in paired_plans(replace(base, wall_ratio=(0.3, 0.6)), base, sweeps=6):
        assert repr(pa) == repr(pb) and a.layers == b.layers
        for v in b.vessels:
            x, y, z = v.points[len(v.points) // 2]
            assert 0.3 - 1e-9 <= v.wall_echogenicity / region_echogenicity(b.layers, x, y, z) <= 0.6 + 1e-9
