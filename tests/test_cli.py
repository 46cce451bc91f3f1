"""The command line as a user meets it: help, clean errors with exit code 2, no tracebacks."""

import os
import subprocess
import sys

from conftest import write_scene


def nightbake(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "nightbake", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd)


def test_help_lists_the_stages():
    r = nightbake("--help")
    assert r.returncode == 0
    for cmd in ("preprocess", "bake", "trace", "compose", "run"):
        assert cmd in r.stdout
    r = nightbake("bake", "--help")
    assert r.returncode == 0 and "--out" in r.stdout


def test_bad_input_is_a_message_not_a_traceback(tmp_path):
    scene = write_scene(tmp_path, [dict(id="a", x=0, y=0, z=8, flux_lm=100)], extra="[photons]\nper_lamp = 0\n")
    r = nightbake("bake", scene, "--out", tmp_path / "out")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "per_lamp" in r.stderr and "scene.toml:9" in r.stderr
    (tmp_path / "lamps.csv").write_text("id,x,y,z,flux_lm\na,0,0,8,100\na,1,1,8,100\n")
    (tmp_path / "scene.toml").write_text((tmp_path / "scene.toml").read_text().replace("per_lamp = 0", ""))
    r = nightbake("run", tmp_path, "--out", tmp_path / "out")
    assert r.returncode == 2 and "lamps.csv:3" in r.stderr and "duplicate lamp id" in r.stderr
    r = nightbake("compose", tmp_path / "nowhere")
    assert r.returncode == 2 and "no such scene file" in r.stderr and "Traceback" not in r.stderr


def test_quiet_run_prints_nothing(tmp_path):
    scene = write_scene(tmp_path, [dict(id="a", x=0, y=0, z=8, flux_lm=100)])
    r = nightbake("run", scene, "--out", tmp_path / "out", "--quiet")
    assert r.returncode == 0 and r.stdout == "" and r.stderr == ""
    assert (tmp_path / "out" / "aerial_L" / "r0_c0.exr").is_file()


def test_set_overrides_a_scene_key_for_one_run(tmp_path):
    scene = write_scene(tmp_path, [dict(id="a", x=0, y=0, z=8, flux_lm=100)])
    r = nightbake("bake", scene, "--out", tmp_path / "out", "--set", "aerial.texel_m=2.0", "--quiet")
    assert r.returncode == 0, r.stderr
    import json

    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["parameters"]["aerial"]["texel_m"] == 2.0
    r = nightbake("bake", scene, "--out", tmp_path / "out", "--set", "aerial.texel=2")
    assert r.returncode == 2 and "unknown key [aerial] texel" in r.stderr and "Traceback" not in r.stderr


def test_device_names_the_opencl_device_or_says_why_none_builds():
    from nightbake.device.runtime import runtime

    r = nightbake("device")
    assert r.returncode == 0 and r.stdout.splitlines()[-1] == f"device: {runtime().identity}"
    assert all(line.startswith("passed over: ") for line in r.stdout.splitlines()[:-1])
    assert nightbake("device", "--quiet").stdout == ""
    r = subprocess.run([sys.executable, "-m", "nightbake", "device"], capture_output=True, text=True,
                       env={**os.environ, "NIGHTBAKE_CL_DEVICE": "no such device"})
    assert r.returncode == 2 and "Traceback" not in r.stderr and "matches no device" in r.stderr
