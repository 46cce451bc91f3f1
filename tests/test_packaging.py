"""A non-editable install ships every module, the kernels and the browser view inside the package."""

import shutil
import subprocess
import sys
import zipfile

from conftest import REPO


def test_wheel_contains_every_module_the_kernels_and_the_viewer(tmp_path):
    src = tmp_path / "src"  # build from a copy: the build leaves build/ and egg-info behind
    src.mkdir()
    for part in ("pyproject.toml", "README.md", "nightbake", "kernels"):
        (shutil.copytree if (REPO / part).is_dir() else shutil.copy)(REPO / part, src / part)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("nightbake-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    kernels = sorted(p.name for p in (REPO / "kernels").iterdir() if p.suffix in (".cl", ".h"))
    assert kernels and all(f"nightbake/device/kernels/{k}" in names for k in kernels)
    modules = {p.relative_to(REPO).as_posix() for p in (REPO / "nightbake").rglob("*.py")}
    assert modules and not modules - names, sorted(modules - names)
    web = {f"nightbake/exports/web/{n}" for n in ("page.html", "nightbake-viewer.js")}
    assert not web - names
