"""The host-kernel contract: constants and structs written once (nightbake/device/contract.py), the kernels
define none of them and use all, struct layouts agree with the device compiler, builds say nothing."""

import re
import uuid
import warnings

import numpy as np
import pytest

from nightbake import tolerances
from nightbake.device import contract
from nightbake.device.runtime import KernelBuildWarning, kernel_dir, runtime


def kernel_code() -> dict[str, str]:
    """Every kernel source file, comments and string literals removed."""
    out = {}
    for f in sorted(kernel_dir().iterdir()):
        if f.suffix in (".cl", ".h"):
            text = re.sub(r"/\*.*?\*/", " ", f.read_text(encoding="utf-8"), flags=re.S)
            out[f.name] = re.sub(r'//[^\n]*|"[^"\n]*"', " ", text)
    return out


def local_defines() -> set[str]:
    return {name for code in kernel_code().values() for name in re.findall(r"#\s*define\s+(\w+)", code)}


def test_kernels_define_no_constant_or_struct_of_the_contract():
    assert not local_defines() & set(contract.defines())
    typedefs = {name for code in kernel_code().values() for name in re.findall(r"}\s*(\w+)\s*;", code)}
    assert not typedefs & set(contract.STRUCTS)


def test_kernels_write_no_tolerance_as_a_literal():
    """A float literal in a kernel equal to a contract value is a copy of it (and would drift)."""
    values = {np.float32(v) for v in contract.defines().values() if isinstance(v, float)}
    for name, code in kernel_code().items():
        for lit in re.findall(r"(?<![\w.])(\d+\.?\d*(?:e[-+]?\d+)?)f\b", code):
            assert np.float32(float(lit)) not in values, f"{name}: {lit}f is a contract value"


def test_every_contract_define_is_used_by_a_kernel():
    words = set(re.findall(r"\w+", " ".join(kernel_code().values())))
    assert not set(contract.defines()) - words


def test_every_constant_a_kernel_names_is_defined():
    """Upper-case names in the kernels are their own defines, the contract's or OpenCL's (an undefined
    name in ``#if`` would silently be 0)."""
    known = local_defines() | set(contract.defines()) | {"INFINITY"}
    for name, code in kernel_code().items():
        used = set(re.findall(r"\b[A-Z][A-Z0-9_]+\b", code))
        assert not used - known, name


def probe(source: str, n: int, defines: dict | None = None) -> np.ndarray:
    """Run ``__kernel void probe(__global float *out)`` (built under the contract) once: out (n,) float32."""
    import pyopencl as cl

    rt = runtime()
    buf = rt.empty((n,), np.float32)
    cl.Kernel(rt.build("probe", source, defines), "probe")(rt.queue, (1,), None, buf)
    return rt.from_device(buf, (n,), np.float32)


def test_struct_layouts_are_the_device_compilers():
    for name, dtype in contract.STRUCTS.items():
        fields = "".join(f"out[{i + 1}] = __builtin_offsetof({name}, {f});" for i, f in enumerate(dtype.names))
        got = probe(f"__kernel void probe(__global float *out) {{ out[0] = sizeof({name}); {fields} }}",
                    1 + len(dtype.names))
        assert got.astype(int).tolist() == [dtype.itemsize] + [dtype.fields[f][1] for f in dtype.names], name


def test_float_defines_reach_the_kernels_bit_for_bit():
    floats = {k: v for k, v in contract.defines().items() if isinstance(v, float)}
    body = "".join(f"out[{i}] = {k};" for i, k in enumerate(floats))
    got = probe(f"__kernel void probe(__global float *out) {{ {body} }}", len(floats))
    assert got.tobytes() == np.array(list(floats.values()), np.float32).tobytes()
    assert floats["FLOOR_EPS"] == tolerances.FLOOR_EPS


def test_the_splat_weight_is_the_kernels():
    d2, kr2 = np.arange(40, dtype=np.float32) * np.float32(0.37), np.float32(1 / 7.3)
    body = "".join(f"out[{i}] = splat_weight({v!r}f, {float(kr2)!r}f);" for i, v in enumerate(d2.tolist()))
    got = probe(f"__kernel void probe(__global float *out) {{ {body} }}", len(d2))
    np.testing.assert_allclose(got, contract.splat_weight(d2, kr2), rtol=1e-6, atol=1e-7)
    assert got[0] == 1 and got[-1] == 0


def uncached(source: str) -> str:
    """``source`` made new to pyopencl's cache of built programs, which keeps the binary, not the log."""
    return f"{source}\n// build {uuid.uuid4()}\n"


@pytest.mark.parametrize("name", sorted(f.stem for f in kernel_dir().glob("*.cl")))
def test_kernels_build_without_compiler_warnings(name):
    source = uncached((kernel_dir() / f"{name}.cl").read_text(encoding="utf-8"))
    variants = [{"KIND": k} for k in (contract.KIND_ISOTROPIC, contract.KIND_COSINE, contract.KIND_TABLE)] \
        if name == "aerial" else [None]  # the aerial kernel is built per profile kind
    for defines in variants:
        with warnings.catch_warnings():
            warnings.simplefilter("error", KernelBuildWarning)
            runtime().build(name, source, defines)


def test_compiler_warnings_reach_python():
    with pytest.warns(KernelBuildWarning, match=r"(?s)talkative\.cl.*talkative\.cl:1:.*parentheses"):
        runtime().build("talkative", uncached("__kernel void probe(__global int *o) { if (o[0] = 3) o[1] = 2; }"))


def test_a_struct_names_all_its_fields():
    s = contract.struct(contract.FLOOR_SLOTS, n_slots=2, side=64, texel=0.25, r_max=30.0, z_top=12.0, raster=1,
                        tiles_x=4)
    assert s.shape == () and s["texel"] == np.float32(0.25)
    with pytest.raises(TypeError, match="tiles_x"):
        contract.struct(contract.FLOOR_SLOTS, n_slots=2, side=64, texel=0.25, r_max=30.0, z_top=12.0, raster=1)
