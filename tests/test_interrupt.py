"""Interrupted and concurrent commands: a killed run leaves no half-written output and its rerun
equals an uninterrupted run; two commands on one output folder take turns and lose nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from nightbake.core.imageio import stale_partials
from nightbake.store.lock import locked
from nightbake.store.manifest import Manifest

from test_staleness import assert_same_outputs, lamps, make_scene, nightbake

EXE = [sys.executable, "-m", "nightbake"]


def slow_scene(folder: Path) -> Path:
    """The staleness scene with enough glass photons that tracing takes seconds."""
    scene = make_scene(folder, lamps())
    scene.write_text(scene.read_text().replace("per_lamp = 20000", "per_lamp = 4000000"))
    return scene


def start(*args) -> subprocess.Popen:
    return subprocess.Popen(EXE + [str(a) for a in args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "COLUMNS": "200"})


def wait_for(cond, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.05)


def recorded_outputs_are_intact(out: Path) -> None:
    m = Manifest(out)
    assert m.outputs_intact(list(m.outputs)), "an output no longer matches its recorded hash"


def test_killed_runs_leave_no_half_written_output_and_rerun_to_the_same_result(tmp_path):
    scene = slow_scene(tmp_path / "scene")
    out = tmp_path / "out"
    for sig in (signal.SIGKILL, signal.SIGINT):
        p = start("run", scene, "--out", out)
        # kill it while it traces: the aerial bake is written, the photon maps are not
        lines = []
        wait_for(lambda: lines.append(p.stdout.readline()) or lines[-1].startswith("bake"))
        time.sleep(0.3)
        p.send_signal(sig)
        output = "".join(lines) + p.communicate(timeout=60)[0]
        assert p.returncode != 0 and "trace      done" not in output, output
        assert "Traceback" not in output, output
        assert sig == signal.SIGKILL or (p.returncode == 130 and "interrupted" in output), output
        recorded_outputs_are_intact(out)
    (out / ".partial-999999-L.exr").write_bytes(b"left by a killed run")
    nightbake("run", scene, "--out", out)
    assert not stale_partials(out)
    recorded_outputs_are_intact(out)
    fresh = tmp_path / "fresh"
    nightbake("run", scene, "--out", fresh)
    assert_same_outputs(out, fresh)


INTERRUPTED = """
import os, signal, sys, time
from nightbake.cli import _interrupt
{install}
try:
    {work}
except KeyboardInterrupt:
    sys.exit(130)
sys.exit(0)
"""


def interrupted(tmp_path: Path, work: str, install: bool = True) -> subprocess.CompletedProcess:
    """Run ``work`` as ``python -m``, as the CLI runs, with (or without) the CLI's Ctrl-C handler."""
    code = INTERRUPTED.format(install="signal.signal(signal.SIGINT, _interrupt)" if install else "", work=work)
    (tmp_path / "interrupted_main.py").write_text(code)
    return subprocess.run([sys.executable, "-m", "interrupted_main"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=60)


def test_ctrl_c_inside_eval_of_a_string_still_exits_130(tmp_path):
    work = 'eval("(os.kill(os.getpid(), signal.SIGINT), time.sleep(5))")'
    assert interrupted(tmp_path, work, install=False).returncode == -signal.SIGINT  # CPython's own ending
    p = interrupted(tmp_path, work)
    assert p.returncode == 130, p.stderr


def test_ctrl_c_during_an_import_waits_for_the_import_to_finish(tmp_path):
    # a native module's initialisation aborts the process on an exception: the module must load whole
    (tmp_path / "slow_module.py").write_text("import os, signal, time\n"
                                            "os.kill(os.getpid(), signal.SIGINT)\n"
                                            "time.sleep(0.3)\n"
                                            "print('loaded', flush=True)\n")
    p = interrupted(tmp_path, "import slow_module; time.sleep(5); print('not interrupted')")
    assert p.returncode == 130 and p.stdout == "loaded\n", (p.stdout, p.stderr)


def test_a_second_command_waits_for_the_first(tmp_path):
    scene = make_scene(tmp_path / "scene", lamps())
    out = tmp_path / "out"
    said = []
    with locked(out, said.append):
        p = start("bake", scene, "--out", out)
        lines = []
        wait_for(lambda: lines.append(p.stdout.readline()) or "waiting for another nightbake" in lines[-1])
        assert p.poll() is None  # still waiting while the lock is held
    output = p.communicate(timeout=120)[0]
    assert p.returncode == 0, "".join(lines) + output
    recorded_outputs_are_intact(out)


def test_concurrent_run_and_trace_lose_nothing(tmp_path):
    """The reproduction: `run` and `trace --lamps` started together on one folder."""
    scene = slow_scene(tmp_path / "scene")
    out = tmp_path / "out"
    a = start("run", scene, "--out", out)
    b = start("trace", scene, "--out", out, "--lamps", "D")
    for p in (a, b):
        output = p.communicate(timeout=300)[0]
        assert p.returncode == 0, output
    m = Manifest(out)
    assert {"A", "B", "C", "D"} <= set(m.photons)  # the run's close lamps and the trace's far one
    recorded_outputs_are_intact(out)
    fresh = tmp_path / "fresh"
    nightbake("run", scene, "--out", fresh)
    nightbake("trace", scene, "--out", fresh, "--lamps", "D")
    for folder in (fresh, out):  # the views again, now with D computed
        nightbake("run", scene, "--out", folder)
    assert_same_outputs(out, fresh)
