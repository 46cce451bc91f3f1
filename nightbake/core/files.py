"""Reading input files: every way the operating system can refuse becomes a NightbakeError that
names the path (a folder where a file should be, no permission, a symlink loop, bytes that are
not the expected text encoding)."""

from __future__ import annotations

import os
from pathlib import Path

from nightbake.errors import NightbakeError


def os_error(e: OSError, path: str | Path | None = None) -> NightbakeError:
    """A NightbakeError for an OSError, naming its file."""
    why = e.strerror or str(e)
    return NightbakeError(f"cannot use: {why}", path if path is not None else e.filename)


def resolve(path: Path, where: str | Path | None = None, line: int | None = None) -> Path:
    """``path`` made absolute with its links followed (Python 3.11 raises RuntimeError on a loop)."""
    try:
        return path.resolve()
    except (RuntimeError, OSError):
        raise NightbakeError(f"{path}: a symbolic link loop", where if where is not None else path, line) \
            from None


def check_file(path: Path, where: str | Path | None = None, line: int | None = None, what: str = "file") -> Path:
    """``path`` resolved, after checking that it is a readable regular file (the error names
    ``where``/``line``, the place that named the file, when given)."""
    p = resolve(path, where, line)
    place = (where, line) if where is not None else (p, None)
    if p.is_dir():
        raise NightbakeError(f"{path} is a folder, not a {what}", *place)
    if not p.exists():
        raise NightbakeError(f"no such {what}: {p}", *place)
    if not p.is_file():
        raise NightbakeError(f"{path} is not a regular file", *place)
    if not os.access(p, os.R_OK):
        raise NightbakeError(f"cannot read {p}: permission denied", *place)
    return p


def read_bytes(path: Path) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as e:
        raise os_error(e, path) from None


def read_text(path: Path, encoding: str = "utf-8") -> str:
    """A text file's contents; undecodable bytes are an error naming the line they are on."""
    return decode_text(read_bytes(path), path, encoding)


def decode_text(data: bytes, path: Path, encoding: str = "utf-8") -> str:
    """The text of file ``path``'s bytes; undecodable bytes (or NUL) are an error naming their line."""
    try:
        text = data.decode(encoding)
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise NightbakeError(f"not {encoding.upper().removesuffix('-SIG')} text (byte 0x{data[e.start]:02x} at offset {e.start})",
                             path, line) from None
    if "\x00" in text:
        raise NightbakeError("holds NUL bytes: a binary file, not text", path, text[:text.index("\x00")].count("\n") + 1)
    return text
