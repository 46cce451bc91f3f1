"""Lamp colour: spectra → tints of luminance 1, SPD files, the lamps column, and views that keep their luminance."""

import colorsys

import numpy as np
import pytest

from nightbake.core.imageio import LUMA, linear_to_srgb, read_exr
from nightbake.errors import NightbakeError
from nightbake.photometry import spectra
from nightbake.stages.compose import LAMP_HEAD_CD_M2
from nightbake.photometry.spectra import NEUTRAL, PRESETS, check_spectrum, read_spd, tint, xyz

from conftest import cli, write_camera, write_scene


def hue_deg(rgb) -> float:
    """Hue of a linear colour as a display shows it (sRGB-encoded): orange lies near 30°."""
    return 360.0 * colorsys.rgb_to_hsv(*linear_to_srgb(np.asarray(rgb) / max(rgb)))[0]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_has_luminance_one_and_lies_in_the_gamut(name):
    for white in ("led-4000k", "D65", "hps"):
        t = tint(name, white)
        assert LUMA @ t == pytest.approx(1.0, abs=1e-12)
        assert (t >= 0).all()


def test_the_white_point_looks_white_and_neutral_is_grey():
    np.testing.assert_allclose(tint("led-4000k", "led-4000k"), 1.0, atol=1e-9)
    np.testing.assert_allclose(tint("hps", "hps"), 1.0, atol=1e-9)
    np.testing.assert_allclose(tint(NEUTRAL, "hps"), 1.0, atol=0)
    np.testing.assert_allclose(tint("D65", "D65"), 1.0, atol=2e-3)  # the SPD's D65 against Rec.709's xy


def test_sodium_is_orange_led_white_and_low_pressure_sodium_clipped_into_the_gamut():
    hps = tint("hps", "led-4000k")
    assert 15 <= hue_deg(hps) <= 45 and hps.min() / hps.max() < 0.3
    led = tint("led-3000k", "led-4000k")
    assert led[0] > led[1] > led[2] and hps.min() / hps.max() < led.min() / led.max() < 0.9  # warmer than white
    lps = tint("lps", "D65")
    assert lps[2] == 0.0 and LUMA @ lps == pytest.approx(1.0)  # 589 nm lies outside Rec.709


def test_an_equal_energy_spectrum_has_the_chromaticity_of_illuminant_e(tmp_path):
    path = tmp_path / "e.csv"
    path.write_text("".join(f"{w},1.0\n" for w in range(360, 831)))
    v = xyz(str(path))
    assert v[1] == 1.0
    np.testing.assert_allclose(v[:2] / v.sum(), [1 / 3, 1 / 3], atol=2e-4)


def test_an_spd_file_of_a_presets_samples_gives_its_tint(tmp_path):
    import colour

    sd = colour.SDS_ILLUMINANTS["LED-B3"]
    path = tmp_path / "led.csv"
    path.write_text("wavelength_nm,power\n" + "".join(f"{w:g},{p!r}\n" for w, p in zip(sd.wavelengths, sd.values)))
    spec = check_spectrum("led.csv", tmp_path)
    assert spec == str(path) and spectra.slug(spec).startswith("spd-")
    np.testing.assert_allclose(tint(spec, "hps"), tint("led-4000k", "hps"), rtol=1e-12)


@pytest.mark.parametrize("text, line, message", [
    ("380,1\n385,x\n", 2, "two numbers"),
    ("380,1\n380,2\n", 2, "does not increase"),
    ("380,1\n385,-1\n", 2, "≥ 0"),
    ("400,1\n780,1\n", None, "must cover"),
    ("".join(f"{w},1\n" for w in range(380, 781, 10)), None, "5 nm"),
    ("".join(f"{w},0\n" for w in range(380, 781, 5)), None, "no power"),
])
def test_a_bad_spd_file_names_its_line(tmp_path, text, line, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(NightbakeError, match=message) as e:
        read_spd(path)
    assert e.value.where == str(path) and e.value.line == line


def test_lamps_csv_spectrum_column_and_default(tmp_path):
    from nightbake.config import load_scene

    scene = write_scene(tmp_path, [dict(id="a", x=0, y=0, z=8, flux_lm=1000, spectrum="hps"),
                                   dict(id="b", x=5, y=0, z=8, flux_lm=1000, spectrum="")],
                        extra='[compose]\nambient_lux = 0.0\n')
    scene.write_text(scene.read_text().replace('file = "lamps.csv"', 'file = "lamps.csv"\ndefault_spectrum = "lps"'))
    from nightbake.workspace import Workspace

    ws = Workspace(load_scene(scene), tmp_path / "out")
    assert ws.lamps.spectra == ("hps", "lps") and ws.lamps.subset([1]).spectra == ("lps",)
    (tmp_path / "lamps.csv").write_text("id,x,y,z,flux_lm,spectrum\na,0,0,8,1000,hps\nb,5,0,8,1000,sodium\n")
    r = cli("bake", str(scene), "--out", str(tmp_path / "out"))
    assert r.exit_code == 2 and "lamps.csv:3" in r.output and "spectrum 'sodium'" in r.output
    (tmp_path / "lamps.csv").write_text("id,x,y,z,flux_lm\na,0,0,8,1000\n")
    scene.write_text(scene.read_text().replace('default_spectrum = "lps"', 'white_point = "moonlight"'))
    r = cli("bake", str(scene), "--out", str(tmp_path / "out"))
    assert r.exit_code == 2 and "scene.toml:" in r.output and "white_point" in r.output


def test_a_colour_view_has_the_luminance_of_the_grey_view_sodium_orange_led_white(tmp_path):
    """Two lamps 80 m apart, sodium and 4000 K LED, seen from above: traced (close) and aerial (far)."""
    rows = [dict(id="S", x=0.0, y=0.0, z=8.0, flux_lm=8000.0, profile="cosine:1", spectrum="hps"),
            dict(id="E", x=80.0, y=0.0, z=8.0, flux_lm=8000.0, profile="cosine:1", spectrum="led-4000k")]
    views = {}
    for colour in (True, False):
        folder = tmp_path / f"c{colour}"
        scene = write_scene(folder, rows if colour else [{k: v for k, v in r.items() if k != "spectrum"}
                                                          for r in rows],
                            boxes=[(10, 8, 20, 18, 10)], names=["blk/a"])
        write_camera(folder / "close.json", position=[40, -60, 25], look_at=[40, 0, 0], width=96, height=48,
                     fov_deg=90)
        out = folder / "out"
        for extra in ([], ["--aerial-only"]):
            r = cli("compose", str(scene), "--out", str(out), "--camera", str(folder / "close.json"), *extra, "--quiet")
            assert r.exit_code == 0, r.output
            views[colour, bool(extra)] = read_exr(out / "views" / ("close-L.exr" if extra else "close.exr"))
    for aerial in (False, True):
        rgb, grey = views[True, aerial], views[False, aerial]
        np.testing.assert_allclose(grey[..., 0], grey[..., 2], rtol=1e-6)
        # the same luminance in cd/m² as before colour, pixel for pixel
        np.testing.assert_allclose(rgb @ LUMA, grey[..., 0], rtol=1e-5, atol=1e-7)
        y = grey[..., 0]
        lit = (y > 0.2 * np.percentile(y, 99)) & (y < 0.1 * LAMP_HEAD_CD_M2)  # lit floor, not the lamp heads
        cols = np.arange(grey.shape[1])[None, :].repeat(grey.shape[0], 0)
        sodium, led = lit & (cols < 48), lit & (cols >= 48)
        assert sodium.sum() > 20 and led.sum() > 20
        s, e = rgb[sodium].mean(axis=0), rgb[led].mean(axis=0)
        assert 15 <= hue_deg(s) <= 45 and s.min() / s.max() < 0.3, s  # orange
        assert e.min() / e.max() > 0.97, e  # white
