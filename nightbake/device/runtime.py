"""OpenCL: one context per process, one build per program and options.

Kernels live in ``kernels/*.cl`` beside a shared header ``nightbake.h``; this
module is the one place that knows where they are (source checkout or
installed package). Every build gets the host-kernel contract
(nightbake/device/contract.py): its constants as ``-D`` defines, its structs
declared ahead of the source. What the compiler says about a build comes back
as a :class:`KernelBuildWarning`. The device is the first CPU device that builds a
kernel, PoCL's before any other, unless ``NIGHTBAKE_CL_DEVICE`` names one (a substring
of the device or platform name). PoCL from PyPI (3.0, LLVM 14) builds nothing on CPUs
newer than its LLVM (AMD Zen 5: "unknown target CPU 'generic'"); there Intel's OpenCL
CPU runtime, the ``opencl-intel`` extra, stands in.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import warnings
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path

import numpy as np

from nightbake.device import contract
from nightbake.errors import NightbakeError


@cache
def kernel_dir() -> Path:
    """Folder of the ``.cl`` sources: ``nightbake/device/kernels`` of the installed package, else the
    repository's top-level ``kernels/`` (an editable install)."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "kernels", here.parent.parent / "kernels"):
        if (candidate / "nightbake.h").is_file():
            return candidate
    raise NightbakeError("OpenCL kernels not found (broken installation?)", here)


LOCAL = {1: (64,), 2: (8, 1), 3: (8, 1, 1)}  # work-group shape per number of dimensions
PROBE = "__kernel void nightbake_probe(__global int *a) { a[0] = 1; }"
INTEL_CPU_LIB = Path(sys.prefix) / "lib" / "libintelocl.so"  # where pip puts intel-opencl-rt
# what a build log holds that is no news: Intel's runtime reports every stage of a build and the
# optimiser's remarks on every kernel
PROGRESS = re.compile(r"(Compilation|Linking|Device build) (started|done)|Options used by backend compiler:.*"
                      r"|Kernel .* was (successfully vectorized.*|not vectorized)|remark: .*"
                      r"|Done\.|Reload Program Binary Object\.")


class KernelBuildError(NightbakeError):
    """A kernel failed to compile; carries the options and the build log."""


class KernelBuildWarning(UserWarning):
    """The OpenCL compiler had something to say about a kernel that built."""


@dataclass
class CLRuntime:
    context: object
    queue: object
    device: object
    passed_over: dict[str, str] = field(default_factory=dict)  # device → why it was not chosen
    _programs: dict = field(default_factory=dict)
    _kernels: dict = field(default_factory=dict)

    @property
    def identity(self) -> str:
        return identity(self.device)

    def kernel(self, program: str, name: str, defines: dict[str, int | float] | None = None):
        """A kernel object, retrieved once per program build (retrieval is not free)."""
        import pyopencl as cl

        key = (program, name, tuple(sorted((defines or {}).items())))
        if key not in self._kernels:
            self._kernels[key] = cl.Kernel(self.program(program, defines), name)
        return self._kernels[key]

    def program(self, name: str, defines: dict[str, int | float] | None = None):
        """Build ``kernels/<name>.cl`` once per set of defines and keep the program."""
        key = (name, tuple(sorted((defines or {}).items())))
        if key not in self._programs:
            source = (kernel_dir() / f"{name}.cl").read_text(encoding="utf-8")
            self._programs[key] = self.build(name, source, defines)
        return self._programs[key]

    def build(self, name: str, source: str, defines: dict[str, int | float] | None = None):
        """Build OpenCL C ``source`` under the host-kernel contract: its structs declared ahead of the
        source, its constants and ``defines`` as ``-D`` options. What the compiler says about a build
        that succeeds comes back as a :class:`KernelBuildWarning` naming the program."""
        import pyopencl as cl

        merged = {**contract.defines(), **(defines or {})}
        options = ["-I", str(kernel_dir()), "-I", str(Path(cl.__file__).parent / "cl"), "-cl-std=CL1.2"] \
            + [f"-D{k}={contract.c_literal(v)}" for k, v in sorted(merged.items())]
        # the source keeps its own file name and line numbers in the compiler's messages
        text = self.preamble + f'#line 1 "{name}.cl"\n' + source
        try:
            with no_notice():
                program = cl.Program(self.context, text).build(options=options)
        except cl.RuntimeError as e:
            raise KernelBuildError(f"building {name}.cl with {' '.join(options)} failed:\n{e}",
                                   kernel_dir() / f"{name}.cl") from None
        log = build_news(program.get_build_info(self.device, cl.program_build_info.LOG))
        if log:
            warnings.warn(f"{name}.cl: the OpenCL compiler says:\n{log}", KernelBuildWarning, stacklevel=2)
        return program

    @cached_property
    def preamble(self) -> str:
        """What every source starts with: the C declarations of the contract's structs, made by pyopencl
        from their dtypes with the layout the device gives them (a dtype that layout would pad is an
        error: the dtype is the definition), and the splat kernel."""
        from pyopencl.tools import get_or_register_dtype, match_dtype_to_c_struct

        decls = []
        for name, dtype in contract.STRUCTS.items():
            with no_notice():  # it builds a program to ask the device for the layout
                matched, decl = match_dtype_to_c_struct(self.device, name, dtype, self.context)
            if matched != dtype:
                raise KernelBuildError(f"struct {name}: the device lays it out as {matched}, not as {dtype}; "
                                       "add the padding to its dtype in nightbake/device/contract.py")
            get_or_register_dtype(name, dtype)
            decls.append(decl)
        return "".join(decls) + contract.SPLAT_WEIGHT_C

    def launch(self, kernel, global_size: tuple[int, ...], *args, local: tuple[int, ...] | None = None) -> None:
        """Enqueue ``kernel`` over at least ``global_size`` work-items (kernels check their bounds).

        The work-group shape is fixed per dimensionality (``LOCAL``) and the global size padded to
        it: PoCL compiles a kernel once per work-group shape, so a shape that followed each call's
        size would recompile for every new size."""
        loc = local or LOCAL[len(global_size)]
        padded = tuple(max(-(-int(g) // k), 1) * k for g, k in zip(global_size, loc))
        kernel(self.queue, padded, loc, *args)

    def to_device(self, array: np.ndarray, writable: bool = False):
        import pyopencl as cl

        mf = cl.mem_flags
        a = np.ascontiguousarray(array)
        if a.nbytes == 0:  # OpenCL forbids empty buffers
            a = np.zeros(1, a.dtype)
        flags = (mf.READ_WRITE if writable else mf.READ_ONLY) | mf.COPY_HOST_PTR
        return cl.Buffer(self.context, flags, hostbuf=a)

    def empty(self, shape, dtype):
        import pyopencl as cl

        nbytes = max(int(np.prod(shape)) * np.dtype(dtype).itemsize, 1)
        return cl.Buffer(self.context, cl.mem_flags.READ_WRITE, size=nbytes)

    def zeros(self, shape, dtype):
        """A device buffer of zeros, filled on the device."""
        import pyopencl as cl

        buf = self.empty(shape, dtype)
        cl.enqueue_fill_buffer(self.queue, buf, np.zeros(1, np.uint8), 0, buf.size)
        return buf

    def fetch(self, buf, shape, dtype, finish=None) -> Deferred:
        """Start copying a buffer to the host behind the work already queued; the result, waited for
        when asked (``finish`` applied to the array), so the host can go on meanwhile."""
        import pyopencl as cl

        out = np.empty(shape, dtype)
        event = cl.enqueue_copy(self.queue, out, buf, is_blocking=False) if out.nbytes else None
        return Deferred(event, out, finish)

    def from_device(self, buf, shape, dtype) -> np.ndarray:
        import pyopencl as cl

        out = np.empty(shape, dtype)
        if out.nbytes:
            cl.enqueue_copy(self.queue, out, buf)
        return out


@contextlib.contextmanager
def no_notice():
    """Without pyopencl's notice that a build log is not empty: :func:`build_news` says what it holds."""
    import pyopencl as cl

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cl.CompilerWarning)
        yield


def build_news(log: str) -> str:
    """A build log without the lines that only report progress."""
    return "\n".join(line for line in log.strip().splitlines() if not PROGRESS.fullmatch(line.strip())).strip()


class Deferred:
    """An array the device is still filling; :meth:`result` waits for it."""

    def __init__(self, event, array: np.ndarray, finish=None):
        self.event, self.array, self.finish = event, array, finish
        self._done = False

    def result(self):
        if not self._done:
            if self.event is not None:
                self.event.wait()
            self.array = self.finish(self.array) if self.finish else self.array
            self._done = True
        return self.array


def label(device) -> str:
    """A device as :attr:`CLRuntime.passed_over` names it: its name and its platform's."""
    return f"{device.name} ({device.platform.name.strip()})"


def identity(device) -> str:
    """What a kernel's bits depend on besides its inputs: the platform, the device and its driver."""
    return f"{device.platform.name} {device.platform.version}; {device.name}; {device.driver_version}"


def register_intel_cpu_runtime() -> None:
    """Show the OpenCL loader the Intel CPU runtime where pip installed it (the .icd file the wheel
    brings names a path of the machine it was built on). Takes effect before the loader's first use."""
    if INTEL_CPU_LIB.is_file():
        known = [p for p in os.environ.get("OCL_ICD_FILENAMES", "").split(":") if p]
        if str(INTEL_CPU_LIB) not in known:
            os.environ["OCL_ICD_FILENAMES"] = ":".join([*known, str(INTEL_CPU_LIB)])


def probe(device) -> tuple[object | None, str]:
    """A context on ``device`` if it builds a kernel, with "", or None and the errors its compiler gave."""
    import pyopencl as cl

    context = cl.Context([device])
    try:
        with no_notice():
            cl.Program(context, PROBE).build()
    except cl.RuntimeError as e:
        errors = [line.strip() for line in str(e).splitlines() if line.lstrip().startswith("error")]
        return None, "; ".join(errors) or str(e).splitlines()[0]
    return context, ""


def preference(device) -> tuple[bool, bool]:
    """Sort key of the devices tried: PoCL's first, then other CPUs, then the rest."""
    import pyopencl as cl

    return ("portable computing language" not in device.platform.name.lower(),
            not device.type & cl.device_type.CPU)


def choose(devices: list, wanted: str, try_build=probe) -> tuple[object, object, dict[str, str]]:
    """The device kernels run on, its context, and why each device tried before it was passed over.

    ``wanted`` (NIGHTBAKE_CL_DEVICE, lower case) picks by name; else the first device in
    :func:`preference` order that builds :data:`PROBE`."""
    if not devices:
        raise NightbakeError("no OpenCL device found (is pocl-binary-distribution installed?)")
    if wanted:
        chosen = [d for d in devices if wanted in d.name.lower() or wanted in d.platform.name.lower()]
        if not chosen:
            names = ", ".join(d.name for d in devices)
            raise NightbakeError(f"NIGHTBAKE_CL_DEVICE={wanted!r} matches no device (have: {names})")
        context, said = try_build(chosen[0])
        if context is None:
            raise NightbakeError(f"NIGHTBAKE_CL_DEVICE={wanted!r}: {chosen[0].name} builds no kernel ({said})")
        return chosen[0], context, {}
    passed: dict[str, str] = {}
    for device in sorted(devices, key=preference):
        context, said = try_build(device)
        if context is not None:
            return device, context, passed
        passed[label(device)] = said
    why = "; ".join(f"{name}: {said}" for name, said in passed.items())
    hint = (" PoCL from PyPI (3.0, LLVM 14) does not know this CPU: install Intel's OpenCL CPU runtime, "
            "pip install 'nightbake[opencl-intel]'" if "unknown target CPU" in why else "")
    raise NightbakeError(f"no OpenCL device here builds a kernel ({why}).{hint}")


@cache
def runtime() -> CLRuntime:
    """The process-wide OpenCL context, queue and device."""
    register_intel_cpu_runtime()
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - dependency problem
        raise NightbakeError(f"pyopencl is not importable: {e}") from None
    devices = [d for p in cl.get_platforms() for d in p.get_devices()]
    device, context, passed = choose(devices, os.environ.get("NIGHTBAKE_CL_DEVICE", "").lower())
    return CLRuntime(context, cl.CommandQueue(context), device, passed)
