"""The OpenCL device: the first that builds a kernel, PoCL's before any other; build logs reduced to news."""

from __future__ import annotations

import os
from types import SimpleNamespace

import pytest

from nightbake.device import runtime as rt
from nightbake.errors import NightbakeError

CPU, GPU = 2, 4  # cl.device_type.CPU, .GPU

# Intel's CPU runtime reports each stage of a build that went well
INTEL_LOG = """Compilation started
Compilation done
Linking started
Linking done
Device build started
Options used by backend compiler: -I /x/pyopencl/cl
Device build done
remark: <unknown>:0:0: 9 instructions in function
Kernel "nightbake_probe" was not vectorized
Kernel "aerial" was successfully vectorized (16)
Done."""


def device(name: str, platform: str, kind: int = CPU):
    return SimpleNamespace(name=name, platform=SimpleNamespace(name=platform), type=kind)


POCL = device("pthread-AMD EPYC", "Portable Computing Language")
INTEL = device("AMD EPYC", "Intel(R) OpenCL")
OTHER_GPU = device("A GPU", "Some Vendor", GPU)


def builds(*failing: str):
    """A probe under which the devices named in ``failing`` say what PoCL 3.0 says on a Zen 5 CPU."""
    return lambda d: ((None, "error: unknown target CPU 'generic'") if d.name in failing
                      else (f"context of {d.name}", ""))


def test_pocl_is_chosen_before_any_other_device_that_builds():
    for order in ([OTHER_GPU, INTEL, POCL], [INTEL, POCL], [POCL, OTHER_GPU]):
        chosen, context, passed = rt.choose(order, "", builds())
        assert chosen is POCL and context == f"context of {POCL.name}" and passed == {}


def test_a_device_that_builds_nothing_is_passed_over_with_what_its_compiler_said():
    chosen, context, passed = rt.choose([OTHER_GPU, POCL, INTEL], "", builds(POCL.name))
    assert chosen is INTEL  # a CPU device before a GPU
    assert passed == {"pthread-AMD EPYC (Portable Computing Language)": "error: unknown target CPU 'generic'"}


def test_no_device_that_builds_is_an_error_that_says_what_to_install():
    with pytest.raises(NightbakeError, match=r"'generic'.*pip install 'nightbake\[opencl-intel\]'"):
        rt.choose([POCL], "", builds(POCL.name))
    with pytest.raises(NightbakeError, match="no OpenCL device found"):
        rt.choose([], "", builds())
    with pytest.raises(NightbakeError, match=r"NIGHTBAKE_CL_DEVICE='cuda' matches no device \(have: pthread"):
        rt.choose([POCL], "cuda", builds())
    with pytest.raises(NightbakeError, match=r"'portable': pthread-AMD EPYC builds no kernel \(error: unknown"):
        rt.choose([INTEL, POCL], "portable", builds(POCL.name))


def test_a_device_named_is_chosen_before_the_preferred_one():
    assert rt.choose([POCL, INTEL], "intel", builds())[0] is INTEL


def test_a_build_log_keeps_only_its_news():
    assert rt.build_news(INTEL_LOG) == ""
    warning = "talkative.cl:3:9: warning: using the result of an assignment as a condition"
    assert rt.build_news(INTEL_LOG.replace("Linking started", warning)) == warning
    assert rt.build_news(f"\n  {warning}\n") == warning


def test_the_runtime_runs_on_the_first_device_here_that_builds_a_kernel():
    """On this machine: every device before the chosen one (in preference order) failed the probe and
    says why; the chosen one builds and runs a kernel."""
    import numpy as np
    import pyopencl as cl

    r = rt.runtime()
    devices = sorted((d for p in cl.get_platforms() for d in p.get_devices()), key=rt.preference)
    names = [rt.label(d) for d in devices]
    if not os.environ.get("NIGHTBAKE_CL_DEVICE"):
        assert list(r.passed_over) == names[:names.index(rt.label(r.device))]
        assert all(r.passed_over.values())
    out = r.zeros((1,), np.int32)
    r.launch(cl.Kernel(r.build("probe", rt.PROBE), "nightbake_probe"), (1,), out)
    assert r.from_device(out, (1,), np.int32)[0] == 1
    assert r.device.name in r.identity and r.device.driver_version in r.identity
