"""Image files: EXR light maps through OpenEXR; PNG previews and input photos (any format) through
OpenImageIO. (OpenImageIO's first EXR costs a process 35 MB, its plugins and thread pool, against
OpenEXR's 4 MB, and it keeps every distinct string attribute it writes or reads for the life of the
process: a facade page's layout, some 80 kB, each page.)

Every write goes to a temporary name in the same folder and is renamed into
place, so an interrupted run never leaves a half-written file; the temporary
names left by a killed run are :func:`stale_partials`. Files hold no time
stamps: identical products are identical bytes, so their hashes mean what they say.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nightbake.core import budget
from nightbake.core.files import check_file
from nightbake.errors import NightbakeError


PARTIAL = ".partial-"  # in the temporary names of files being written


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it into place on success."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}{PARTIAL}{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def link_or_copy(src: Path, dst: Path) -> None:
    """Put ``src``'s bytes at ``dst`` atomically: a hard link where the file system allows (every write
    here renames a new file into place, so linked files never change under each other), else a copy."""
    import shutil

    with atomic_path(dst) as tmp:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)


def stale_partials(folder: Path) -> list[Path]:
    """The temporary files a killed writer left in ``folder`` (any depth)."""
    return sorted(p for p in folder.rglob(f".*{PARTIAL}*") if p.is_file())


@dataclass(frozen=True)
class Chunked:
    """An array :func:`write_npz` writes piece by piece (blocks of rows), never whole: its dtype, shape and pieces."""

    dtype: np.dtype
    shape: tuple[int]
    pieces: Callable[[], Iterator[np.ndarray]]


def write_npz(path: Path, **arrays: np.ndarray | Chunked) -> None:
    """Write arrays as an uncompressed .npz (what ``np.savez`` writes, without its entries' time
    stamps); ``path`` is the temporary name of an :func:`atomic_path`. A :class:`Chunked` array is
    written piece by piece, the same bytes as the whole array."""
    import zipfile

    with zipfile.ZipFile(path, "w") as z:
        for name, a in arrays.items():
            with z.open(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), "w",
                        force_zip64=True) as f:
                if isinstance(a, Chunked):
                    np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(np.dtype(a.dtype)),
                                                             "fortran_order": False, "shape": tuple(a.shape)})
                    for piece in a.pieces():
                        f.write(np.ascontiguousarray(piece, a.dtype).tobytes())
                else:
                    np.lib.format.write_array(f, np.asanyarray(a), allow_pickle=False)


class NpyAppender:
    """A .npy file written a block of rows at a time, its length known only when closed: its header takes a
    fixed ``HEADER`` bytes and is written last. ``rows`` reads back what is written so far."""

    HEADER = 128

    def __init__(self, path: Path, dtype, row_shape: tuple[int, ...] = ()):
        self.path, self.dtype, self.row_shape, self.n = Path(path), np.dtype(dtype), tuple(row_shape), 0
        self.file = open(self.path, "w+b")
        self.file.write(bytes(self.HEADER))

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, self.dtype).reshape(-1, *self.row_shape)
        self.file.write(rows.tobytes())
        self.n += len(rows)

    def close(self) -> Path:
        """Write the header; the file is a .npy of (n, *row_shape)."""
        if not self.file.closed:
            text = repr({"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False,
                         "shape": (self.n, *self.row_shape)})
            head = np.lib.format.MAGIC_PREFIX + b"\x01\x00"
            body = text.encode("latin1")
            body += b" " * (self.HEADER - len(head) - 2 - len(body) - 1) + b"\n"
            self.file.seek(0)
            self.file.write(head + len(body).to_bytes(2, "little") + body)
            self.file.close()
        return self.path

    def array(self) -> FileArray:
        """What it holds, left in the file."""
        self.close()
        return FileArray(self.path, self.HEADER, self.dtype, (self.n, *self.row_shape))


def npy_member(path: Path) -> tuple[int, np.dtype, tuple[int, ...]]:
    """Where the array of a .npy file lies: (byte offset of its data, dtype, shape)."""
    with open(path, "rb") as f:
        return _npy_header(f)


def _npy_header(f) -> tuple[int, np.dtype, tuple[int, ...]]:
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read(f)
    if fortran or dtype.hasobject:
        raise ValueError("not a plain C-ordered array")
    return f.tell(), dtype, shape


def npz_members(path: Path) -> dict[str, tuple[int, np.dtype, tuple[int, ...]]]:
    """Where each array of an uncompressed .npz (:func:`write_npz`) lies: name → (byte offset of its
    data in the file, dtype, shape) — so that a range of it can be read without the rest."""
    import struct
    import zipfile

    out = {}
    with zipfile.ZipFile(path) as z, open(path, "rb") as f:
        for info in z.infolist():
            if info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy"):
                continue
            f.seek(info.header_offset)
            local = f.read(30)  # the local file header: its name and extra field lengths end it
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            f.seek(info.header_offset + 30 + name_len + extra_len)
            try:
                out[info.filename[:-4]] = _npy_header(f)
            except ValueError:  # (an array no range of which is a range of its elements)
                continue
    return out


class FileArray(np.lib.mixins.NDArrayOperatorsMixin):
    """An array of an uncompressed .npz (:func:`write_npz`) left in the file: indexing its first axis with
    a slice, an integer or an index array reads the rows asked for (nearby rows in one read), and anything
    else reads it whole, so it behaves as the array. A stage reads the triangles it works on, not a city's;
    the file is kept open, so a newer file renamed into its place does not change it."""

    GAP = 2048  # rows between two asked for that one read still spans

    def __init__(self, path: Path, offset: int, dtype: np.dtype, shape: tuple[int, ...]):
        self.path, self.offset, self.dtype, self.shape = Path(path), int(offset), np.dtype(dtype), tuple(shape)
        self._fd = os.open(self.path, os.O_RDONLY)

    def __del__(self) -> None:
        if getattr(self, "_fd", None) is not None:
            os.close(self._fd)
            self._fd = None

    def __getstate__(self) -> dict:
        return {k: getattr(self, k) for k in ("path", "offset", "dtype", "shape")}

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def rows(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` (a new array)."""
        row = self.dtype.itemsize * int(np.prod(self.shape[1:]))
        n = max(stop - start, 0)
        return np.frombuffer(os.pread(self._fd, n * row, self.offset + start * row), self.dtype
                             ).reshape(n, *self.shape[1:]).copy()

    def __getitem__(self, key):
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) and key else (key, ())
        if isinstance(first, slice):
            start, stop, step = first.indices(len(self))
            out = self.rows(start, stop)[::step] if step > 0 else np.asarray(self)[first]
        elif isinstance(first, (int, np.integer)):
            i = int(first) + (len(self) if first < 0 else 0)
            if not 0 <= i < len(self):
                raise IndexError(f"index {int(first)} is out of bounds for axis 0 with size {len(self)}")
            return self.rows(i, i + 1)[0][rest] if rest else self.rows(i, i + 1)[0]
        elif first is Ellipsis or first is None or not hasattr(first, "__len__"):
            return np.asarray(self)[key]
        else:
            out = self._gather(np.asarray(first))
        return out[(slice(None), *rest)] if rest else out

    def _gather(self, idx: np.ndarray) -> np.ndarray:
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        flat = idx.astype(np.int64).ravel()
        flat = np.where(flat < 0, flat + len(self), flat)
        if len(flat) and (flat.min() < 0 or flat.max() >= len(self)):
            raise IndexError(f"an index is out of bounds for axis 0 with size {len(self)}")
        ascending = bool((np.diff(flat) > 0).all())  # as a stage mostly asks: no sort needed
        u, inv = (flat, None) if ascending else np.unique(flat, return_inverse=True)
        cut = np.r_[0, np.flatnonzero(np.diff(u) > self.GAP) + 1, len(u)]
        parts = [self.rows(int(u[a]), int(u[b - 1]) + 1)[u[a:b] - u[a]] for a, b in zip(cut[:-1], cut[1:]) if b > a]
        got = np.concatenate(parts) if parts else np.zeros((0, *self.shape[1:]), self.dtype)
        return (got if inv is None else got[inv]).reshape(*idx.shape, *self.shape[1:])

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        whole = self.rows(0, len(self)) if self.shape else self.rows(0, 1).reshape(())
        return whole if dtype is None else whole.astype(dtype)

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        inputs = tuple(np.asarray(x) if isinstance(x, FileArray) else x for x in inputs)
        return getattr(ufunc, method)(*inputs, **kwargs)

    def __getattr__(self, name: str):  # astype, max, reshape, …: those of the whole array
        if name.startswith("__") or name in ("path", "offset", "dtype", "shape", "_fd"):
            raise AttributeError(name)
        return getattr(np.asarray(self), name)


def npz_arrays(path: Path) -> dict[str, FileArray]:
    """Every array of an uncompressed .npz (:func:`write_npz`) left in the file: nothing is read until asked."""
    return {k: FileArray(path, *v) for k, v in npz_members(path).items()}


def write_text(path: Path, text: str) -> None:
    """Write a UTF-8 text file atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (imported on first use: it is slow to load)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> None:
    """Write a matplotlib figure as a PNG atomically, and free it."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    pyplot().close(fig)


def write_exr(path: Path, pixels: np.ndarray, channels: tuple[str, ...] | None = None,
              attributes: dict[str, str | float | int] | None = None, allow_nan: bool = False) -> None:
    """Write (H, W) or (H, W, C) float32 pixels as an RLE-compressed float EXR, with ``nightbake:``
    ``attributes``; NaN only where ``allow_nan`` (a measurement's texels under buildings)."""
    import OpenEXR

    a = np.asarray(pixels, np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    bad = np.isinf(a) if allow_nan else ~np.isfinite(a)
    if bad.any():  # garbage is an error, never a product
        raise NightbakeError(f"refusing to write {int(bad.sum())} non-finite values (an input out of range?)", path)
    c = a.shape[2]
    names = tuple(channels or {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(c) or (
        f"c{i}" for i in range(c)))
    planes = {n: np.ascontiguousarray(a[:, :, i]) for i, n in enumerate(names)}
    # RLE: lit maps of float noise hardly compress (zip saves 9 % of L), zeros do; it writes L 1.6× and
    # reads it 2.2× as fast as zip. No time stamp: identical maps are identical files
    header = {"compression": OpenEXR.RLE_COMPRESSION}
    for k, v in (attributes or {}).items():
        header[f"nightbake:{k}"] = v if isinstance(v, str) else int(v) if isinstance(v, (int, np.integer)) \
            else float(v)
    with atomic_path(path) as tmp:
        try:
            OpenEXR.File(header, planes).write(str(tmp))
        except RuntimeError as e:
            raise NightbakeError(f"cannot write EXR: {e}", path) from None


def _open_exr(path: Path, header_only: bool = False):
    import OpenEXR

    check_file(Path(path), what="image")
    try:
        return OpenEXR.File(str(path), separate_channels=True, header_only=header_only)
    except RuntimeError as e:
        raise NightbakeError(f"cannot read EXR: {e}", path) from None


def read_exr_attributes(path: Path) -> dict[str, str | float | int]:
    """The ``nightbake:`` attributes of an EXR's header (without the prefix), its pixels unread."""
    return _attributes(_open_exr(path, header_only=True).header())


def _attributes(header: dict) -> dict[str, str | float | int]:
    return {k.partition(":")[2]: v for k, v in header.items() if k.startswith("nightbake:")}


def write_png(path: Path, rgb8: np.ndarray) -> None:
    """Write an (H, W, 3) or (H, W, 4) uint8 image, row 0 at the top."""
    import OpenImageIO as oiio

    a = np.ascontiguousarray(rgb8, dtype=np.uint8)
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], oiio.UINT8)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(str(tmp))
        if out is None or not out.open(str(tmp), spec) or not out.write_image(a):
            raise NightbakeError(f"cannot write PNG: {oiio.geterror()}", path)
        out.close()


def read_image(path: Path) -> np.ndarray:
    """Read any image as float32 (H, W, C); 8/16-bit files are scaled to [0, 1], row 0 at the top."""
    import OpenImageIO as oiio

    check_file(Path(path), what="image")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise NightbakeError(f"cannot read image: {oiio.geterror() or 'unknown format'}", path)
    try:
        spec = inp.spec()
        budget.require(float(spec.width) * spec.height * spec.nchannels, "values", f"an image of {spec.width} × "
                       f"{spec.height} pixels, {spec.nchannels} channels", 48, "make it smaller", path)
        if spec.width * spec.height * spec.nchannels == 0:
            raise NightbakeError("the image holds no pixels", path)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
    finally:
        inp.close()
    if pixels is None:
        raise NightbakeError(f"cannot decode image: {oiio.geterror()}", path)
    a = np.asarray(pixels, np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise NightbakeError(f"non-finite pixel value at row {bad[0]}, column {bad[1]}", path)
    return a


def read_exr(path: Path) -> np.ndarray:
    """Read a float EXR (one :func:`write_exr` wrote, or any other): (H, W) float32 for one channel, else
    (H, W, C): R, G, B and A first, in that order, then the others in the file's."""
    return read_exr_and_attributes(path)[0]


def read_exr_and_attributes(path: Path) -> tuple[np.ndarray, dict[str, str | float | int]]:
    """:func:`read_exr`'s pixels and :func:`read_exr_attributes`' attributes, from one read of the header."""
    head = _open_exr(path, header_only=True).header()
    (x0, y0), (x1, y1) = head["dataWindow"]
    w, h, c = int(x1) - int(x0) + 1, int(y1) - int(y0) + 1, len(head["channels"])
    budget.require(float(w) * h * c, "values", f"an image of {w} × {h} pixels, {c} channels", 48, "make it smaller",
                   path)
    planes = _open_exr(path).channels()
    names = sorted(planes, key=lambda n: ("RGBA".index(n), "") if n in ("R", "G", "B", "A") else (4, n))
    a = np.stack([np.asarray(planes[n].pixels, np.float32) for n in names], axis=-1)
    if not np.isfinite(a).all():
        bad = np.argwhere(~np.isfinite(a))[0]
        raise NightbakeError(f"non-finite pixel value at row {bad[0]}, column {bad[1]}", path)
    return a[:, :, 0] if c == 1 else a, _attributes(head)


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec.709 linear RGB → luminance Y


def linear_to_srgb(v: np.ndarray) -> np.ndarray:
    v = np.clip(np.asarray(v, np.float64), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)
