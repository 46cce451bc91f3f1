"""Scene and camera files: valid ones resolve, bad ones fail naming the file, key and line."""

import math

import pytest

from nightbake.config import documented_keys, load_camera, load_scene
from nightbake.errors import NightbakeError

from conftest import REPO, write_camera, write_scene


def scene_with(tmp_path, extra: str):
    return write_scene(tmp_path, [dict(id="a", x=0, y=0, z=8, flux_lm=1000)], extra=extra)


def test_defaults_and_overrides(tmp_path):
    s = load_scene(scene_with(tmp_path, "[photons]\nper_lamp = 1000\n"), {"photons": {"seed": 7}})
    assert s.photons.per_lamp == 1000          # scene file over default
    assert s.photons.seed == 7                 # CLI override over scene file
    assert s.aerial.r_max_m == 30.0 and s.grid.cell_m == 40.0 and s.photons.diffuse_bounces == 0
    assert s.buildings is None and s.night is None  # absent tables: model only what the scene has
    s2 = load_scene(tmp_path, {"photons": {"per_lamp": 5}})  # the folder works as SCENE too
    assert s2.photons.per_lamp == 5


@pytest.mark.parametrize("extra, message, line", [
    ("[photons]\nper_lamps = 3\n", "unknown key [photons] per_lamps", 9),
    ("[nonsense]\na = 1\n", "unknown table [nonsense]", 8),
    ("[photons]\nper_lamp = -5\n", "must be ≥ 1", 9),
    ("[aerial]\nr_max_m = nan\n", "must be finite", 9),
    ("[aerial]\ntexel_m = inf\n", "must be finite", 9),
    ("[photons]\nper_lamp = 1.5\n", "expected an integer", 9),
    ("[floor]\northophoto = \"missing.png\"\nbounds = [0, 0, 1, 1]\n", "no such file", 9),
    ("[improve]\ntexel_m = 0.3\n", "power-of-two multiple", 9),
    ("[photons]\nper_lamp = \n", "not valid TOML", None),
    ("[photons]\ndirect = \"rays\"\n", "choose one of 'gather', 'photons'", 9),
    ("[photons]\ngather_samples = 5\n", "must be a square number", 9),
    ("[aerial]\nfacade_model = \"guess\"\n", "choose one of 'unoccluded', 'paper'", 9),
])
def test_bad_scene_names_key_and_line(tmp_path, extra, message, line):
    path = scene_with(tmp_path, extra)
    with pytest.raises(NightbakeError) as e:
        load_scene(path)
    assert message in str(e.value)
    assert e.value.where == str(path)
    if line is not None:
        assert e.value.line == line, str(e.value)


def test_missing_required_table(tmp_path):
    p = tmp_path / "scene.toml"
    p.write_text('[scene]\nname = "x"\n')
    with pytest.raises(NightbakeError, match=r"missing table \[lamps\]"):
        load_scene(p)


def test_camera_validation(tmp_path):
    cam = load_camera(write_camera(tmp_path / "c.json", position=[105, 200, 10]), origin=(100.0, 200.0))
    assert cam.position == (5.0, 0.0, 10.0)  # world → local
    right, up, fwd = cam.basis()
    assert math.isclose(abs(right @ up) + abs(up @ fwd), 0.0, abs_tol=1e-12)
    for kw, msg in [(dict(fov_deg=0), "fov_deg"), (dict(width=0), "width"), (dict(exposure=-1), "exposure"),
                    (dict(up=[0, 1, 1.5]), None), (dict(position=[0, 0, 0]), "look_at"),
                    (dict(position=[0, 0, "x"]), "position"), (dict(zoom=2), "unknown key")]:
        p = write_camera(tmp_path / "bad.json", **kw)
        if msg is None:
            load_camera(p)
            continue
        with pytest.raises(NightbakeError, match=msg):
            load_camera(p)
    (tmp_path / "broken.json").write_text('{"position": [0, 0,\n 1]')
    with pytest.raises(NightbakeError) as e:
        load_camera(tmp_path / "broken.json")
    assert e.value.line == 2


def test_readme_documents_every_scene_key():
    readme = (REPO / "README.md").read_text()
    missing = [k for k in documented_keys() if f"`{k.split('] ')[1]}`" not in readme]
    assert not missing, f"README lacks: {missing}"


def test_set_overrides_parse_values_and_name_bad_keys(tmp_path):
    from nightbake.config import parse_overrides

    over = parse_overrides(["photons.gather_samples=16", "photons.direct=photons", "aerial.r_max_m=12.5",
                            'scene.name="x y"'])
    assert over == {"photons": {"gather_samples": 16, "direct": "photons"}, "aerial": {"r_max_m": 12.5},
                    "scene": {"name": "x y"}}
    s = load_scene(scene_with(tmp_path, ""), over)
    assert s.photons.gather_samples == 16 and s.photons.direct == "photons" and s.aerial.r_max_m == 12.5
    for bad, message in (("photons.gather_sample=4", "unknown key [photons] gather_sample"),
                         ("light.x=1", "unknown table [light]"), ("photons=4", "TABLE.KEY=VALUE")):
        with pytest.raises(NightbakeError, match=message.replace("[", r"\[").replace("]", r"\]")):
            parse_overrides([bad])
    with pytest.raises(NightbakeError, match="choose one of"):
        load_scene(tmp_path, parse_overrides(["photons.direct=rays"]))


@pytest.mark.parametrize("mesh", ["city.ply", "city.glb"])
def test_without_lamps_or_an_origin_the_origin_is_the_buildings_centre(tmp_path, mesh):
    """The centre of the mesh's box (x 300,010–300,150, y 5,000,020–5,000,060), rounded to 100 m."""
    from conftest import write_boxes

    write_boxes(tmp_path / mesh, [(300010, 5000020, 300050, 5000060, 10), (300120, 5000020, 300150, 5000040, 6)])
    (tmp_path / "lamps.csv").write_text("id,x,y,z,flux_lm\n")
    (tmp_path / "scene.toml").write_text(f'[scene]\nname = "far"\n[lamps]\nfile = "lamps.csv"\n'
                                         f'[buildings]\nmesh = "{mesh}"\n')
    scene = load_scene(tmp_path / "scene.toml")
    assert scene.scene.origin == (300100.0, 5000000.0)
    assert "the centre of the buildings" in scene.notices[-1]
