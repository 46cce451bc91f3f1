"""Shared helpers: tiny scenes with closed-form answers, and the real data beside the checkout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared(rel: str) -> Path:
    """A file of ../shared/data; the test skips when the folder is absent."""
    p = SHARED_DATA / rel
    if not p.exists():
        pytest.skip(f"real data not available: {p} (../shared is absent)")
    return p


def box_mesh(x0, y0, x1, y1, h):
    import trimesh

    m = trimesh.creation.box(extents=(x1 - x0, y1 - y0, h))
    m.apply_translation(((x0 + x1) / 2, (y0 + y1) / 2, h / 2))
    return m


def write_boxes(path: Path, boxes: list[tuple], names: list[str] | None = None, origin=(0.0, 0.0)) -> Path:
    """Write boxes (x0, y0, x1, y1, h) in world coordinates as one mesh file; named nodes if ``names``
    (then the vertices are local to ``origin`` and the nodes carry the offset, as glTF wants)."""
    import trimesh

    if names is None:
        trimesh.util.concatenate([box_mesh(*b) for b in boxes]).export(str(path))
        return path
    to_world = np.eye(4)
    to_world[:2, 3] = origin
    scene = trimesh.Scene()
    for (x0, y0, x1, y1, h), n in zip(boxes, names):
        scene.add_geometry(box_mesh(x0 - origin[0], y0 - origin[1], x1 - origin[0], y1 - origin[1], h),
                           node_name=n, geom_name=n, transform=to_world)
    scene.export(str(path))
    return path


def write_scene(folder: Path, lamps: list[dict], *, boxes: list[tuple] | None = None, names=None,
                extra: str = "", origin=(0.0, 0.0), mesh_name: str = "buildings.glb") -> Path:
    """A scene folder with lamps (dicts of CSV columns, world coordinates) and optional boxes."""
    folder.mkdir(parents=True, exist_ok=True)
    optional = ("profile", "azimuth_deg", "tilt_deg", "dimming", "spectrum")
    cols = ["id", "x", "y", "z", "flux_lm"] + [c for c in optional if any(c in lp for lp in lamps)]
    rows = [",".join(cols)] + [",".join(str(lp.get(c, "")) for c in cols) for lp in lamps]
    (folder / "lamps.csv").write_text("\n".join(rows) + "\n")
    text = f'[scene]\nname = "test"\norigin = [{origin[0]}, {origin[1]}]\n\n[lamps]\nfile = "lamps.csv"\n'
    if boxes:
        write_boxes(folder / mesh_name, boxes, names, origin)
        text += f'\n[buildings]\nmesh = "{mesh_name}"\n'
    (folder / "scene.toml").write_text(text + "\n" + extra)
    return folder / "scene.toml"


def write_camera(path: Path, **kw) -> Path:
    cam = dict(position=[0, -30, 20], look_at=[0, 0, 0], up=[0, 0, 1], fov_deg=60, width=64, height=48,
               exposure=1.0)
    cam.update(kw)
    path.write_text(json.dumps(cam))
    return path


@pytest.fixture(scope="session")
def sample_profile(tmp_path_factory):
    """The sample city's asymmetric street optic (an IES file the project writes)."""
    from nightbake.photometry.ies import read_ies
    from nightbake.photometry.write import street_luminaire_ies

    f = tmp_path_factory.mktemp("ies") / "street.ies"
    f.write_text(street_luminaire_ies("TEST-STREET", 10000.0, 0.85))
    return read_ies(f)


def ies_text(v, h, cd, lumens=1000.0, multiplier=1.0, ptype=1, tilt="NONE", edition="LM-63-2002"):
    """A minimal LM-63 file; ``cd`` is (len(h), len(v)) as the file stores it (plane by plane)."""
    rows = [f"IESNA:{edition}", "[TEST] nightbake test", f"TILT={tilt}",
            f"1 {lumens} {multiplier} {len(v)} {len(h)} {ptype} 2 0 0 0", "1 1 50",
            " ".join(f"{a:g}" for a in v), " ".join(f"{a:g}" for a in h)]
    rows += [" ".join(f"{x:.6f}" for x in plane) for plane in np.asarray(cd)]
    return "\n".join(rows) + "\n"


def ldt_text(isym, c_angles, g_angles, planes, flux=5000.0, n_lamps=1, lorl=80.0, sets=1):
    """A minimal EULUMDAT file; ``planes`` holds the stored planes (cd/klm) in file order."""
    rows = ["nightbake test", "1", str(isym), str(len(c_angles)), "0", str(len(g_angles)), "0", "r", "lum",
            "n", "f.ldt", "today", "100", "0", "50", "80", "0", "40", "40", "40", "40", "100", str(lorl), "1.0",
            "0", str(sets)]
    for k in range(sets):
        rows += [str(n_lamps), f"LED{k}", str(flux * (1 + k)), "3000K", "80", "40"]
    rows += ["0.5"] * 10 + [f"{a:g}" for a in c_angles] + [f"{a:g}" for a in g_angles]
    rows += [f"{x:.6f}" for plane in np.asarray(planes) for x in plane]
    return "\n".join(rows) + "\n"


def cli(*args):
    """Run the command line in this process (OpenCL starts once for the whole session): a click
    Result with ``exit_code``, ``output`` (stdout and stderr) and ``exception``."""
    from typer.testing import CliRunner

    from nightbake.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def raw_exr(path: Path, a: np.ndarray) -> Path:
    """Write (H, W, C) float32 pixels as an EXR as they are (non-finite included: a hostile input)."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], oiio.FLOAT))
    out.write_image(np.ascontiguousarray(a, np.float32))
    out.close()
    return path
