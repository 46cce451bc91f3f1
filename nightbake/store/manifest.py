"""manifest.json: the single record of what an output folder holds and how it was made.

Schema (``SCHEMA``): ``scene`` (path, name, origin), ``versions``, ``inputs``
(every input file with its sha256), ``parameters`` (the resolved
configuration), ``stages`` (per stage: key, status, seconds, outputs),
``outputs`` (every file with sha256, shape, channels, units, world↔texel
transform), ``lamps`` (per-lamp state), ``photons`` (per-lamp statistics),
``cache`` (LRU state) and ``views``. It is rewritten atomically after every
stage.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from nightbake.errors import NightbakeError
from nightbake.core.imageio import atomic_path

SCHEMA = "nightbake-manifest/1"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_json(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def versions() -> dict[str, str]:
    """Versions of nightbake and the libraries that shape its numbers."""
    from importlib import metadata

    out = {"nightbake": metadata.version("nightbake") if _installed() else "source",
           "python": platform.python_version()}
    for dist in ("numpy", "pyopencl", "pocl-binary-distribution", "OpenImageIO", "trimesh", "xatlas", "shapely"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def _installed() -> bool:
    from importlib import metadata

    try:
        metadata.version("nightbake")
        return True
    except metadata.PackageNotFoundError:
        return False


class Manifest:
    """Read-modify-write access to ``DIR/manifest.json``."""

    def __init__(self, out_dir: Path):
        self.dir = out_dir
        self.path = out_dir / "manifest.json"
        if self.path.is_file():
            try:
                self.data = json.loads(self.path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as e:
                raise NightbakeError(f"corrupt manifest ({e.msg}); delete the output folder to start over",
                                     self.path, e.lineno) from None
            if self.data.get("schema") != SCHEMA:
                raise NightbakeError(f"manifest schema {self.data.get('schema')!r} is not {SCHEMA!r}; "
                                     "use a fresh output folder", self.path)
        else:
            self.data = {"schema": SCHEMA}
        for key in ("inputs", "stages", "outputs", "lamps", "photons", "views"):
            self.data.setdefault(key, {})

    def save(self) -> None:
        self.data["versions"] = versions()
        self.data["updated"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
        self.dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.path) as tmp:
            tmp.write_text(json.dumps(self.data, indent=2, sort_keys=False, default=_default) + "\n",
                           encoding="utf-8")

    # ------------------------------------------------------------------ records
    def record_input(self, role: str, path: Path) -> str:
        digest = sha256_file(path)
        self.data["inputs"][role] = {"path": str(path), "sha256": digest}
        return digest

    def record_output(self, name: str, path: Path, **info: Any) -> str:
        digest = sha256_file(path)
        rel = os.path.relpath(path, self.dir)
        self.data["outputs"][name] = {"path": rel, "sha256": digest, **info}
        return digest

    def output_path(self, name: str) -> Path | None:
        rec = self.data["outputs"].get(name)
        return None if rec is None else self.dir / rec["path"]

    def outputs_intact(self, names: list[str]) -> bool:
        """All named outputs exist and still have the recorded hashes."""
        for name in names:
            rec = self.data["outputs"].get(name)
            if rec is None:
                return False
            p = self.dir / rec["path"]
            if not p.is_file() or sha256_file(p) != rec["sha256"]:
                return False
        return True

    def output_hashes(self, names: list[str]) -> dict[str, str]:
        return {n: self.data["outputs"][n]["sha256"] for n in names if n in self.data["outputs"]}


def _default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")
