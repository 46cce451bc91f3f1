"""OpenCL: one context per process, one build per program and options.

Kernels live in ``kernels/*.cl`` beside a shared header ``nightbake.h``; this
module is the one place that knows where they are (source checkout or
installed package). Every build gets the host-kernel contract
(nightbake/device/contract.py): its constants as ``-D`` defines, its structs
declared ahead of the source. What the compiler says about a build comes back
as a :class:`KernelBuildWarning`. The device is PoCL's CPU device unless
``NIGHTBAKE_CL_DEVICE`` names another (a substring of the device name).
"""

from __future__ import annotations

import os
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


class KernelBuildError(NightbakeError):
    """A kernel failed to compile; carries the options and the build log."""


class KernelBuildWarning(UserWarning):
    """The OpenCL compiler had something to say about a kernel that built."""


@dataclass
class CLRuntime:
    context: object
    queue: object
    device: object
    _programs: dict = field(default_factory=dict)
    _kernels: dict = field(default_factory=dict)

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
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", cl.CompilerWarning)  # pyopencl's notice of a log, shown below
                program = cl.Program(self.context, text).build(options=options)
        except cl.RuntimeError as e:
            raise KernelBuildError(f"building {name}.cl with {' '.join(options)} failed:\n{e}",
                                   kernel_dir() / f"{name}.cl") from None
        log = program.get_build_info(self.device, cl.program_build_info.LOG).strip()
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


@cache
def runtime() -> CLRuntime:
    """The process-wide OpenCL context, queue and device."""
    try:
        import pyopencl as cl
    except ImportError as e:  # pragma: no cover - dependency problem
        raise NightbakeError(f"pyopencl is not importable: {e}") from None
    wanted = os.environ.get("NIGHTBAKE_CL_DEVICE", "").lower()
    devices = [d for p in cl.get_platforms() for d in p.get_devices()]
    if not devices:
        raise NightbakeError("no OpenCL device found (is pocl-binary-distribution installed?)")
    if wanted:
        chosen = [d for d in devices if wanted in d.name.lower() or wanted in d.platform.name.lower()]
        if not chosen:
            names = ", ".join(d.name for d in devices)
            raise NightbakeError(f"NIGHTBAKE_CL_DEVICE={wanted!r} matches no device (have: {names})")
    else:
        chosen = [d for d in devices if "portable computing language" in d.platform.name.lower()] or devices
    device = chosen[0]
    context = cl.Context([device])
    return CLRuntime(context, cl.CommandQueue(context), device)
