"""The particle dataset format: HDF5, one file per split, one group per scene.

Layout (all arrays little-endian; units in each dataset's ``units`` attribute)::

    /                       attrs: format="liphys.particles", format_version, split
    /<scene>/positions      [T, N, 3] float32, m
    /<scene>/velocities     [T, N, 3] float32, m/s
    /<scene>/frame_times    [T] float64, s (the solver's clock at each frame)
    /<scene>/body_index     [N] int16, which fluid body each particle belongs to
    /<scene>/viscosity      [N] float32, per particle (from its body)
    /<scene>/density        [N] float32, kg/m^3, per particle
    /<scene>/boundary/positions  [M, 3] float32, m, on the container walls
    /<scene>/boundary/normals    [M, 3] float32, unit, pointing into the fluid
        attrs: particle_radius, fps, dt, n_frames, n_particles, container, seed,
               spec (JSON SceneSpec), bodies (JSON), solver (JSON settings, version, stats)
    /failed/<scene>         attrs: error, log, spec — a scene the solver failed on

Files are written whole to a temporary name and renamed, so a reader never sees a
half-written file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from liphys.errors import DatasetError

FORMAT_NAME = "liphys.particles"
FORMAT_VERSION = 1
JSON_ATTRS = ("spec", "bodies", "solver")


@dataclass
class SceneRecord:
    """One simulated scene as stored in a split file."""

    name: str
    positions: np.ndarray
    velocities: np.ndarray
    frame_times: np.ndarray
    body_index: np.ndarray
    viscosity: np.ndarray
    density: np.ndarray
    boundary_positions: np.ndarray
    boundary_normals: np.ndarray
    attrs: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.positions.shape[0]

    @property
    def n_particles(self) -> int:
        return self.positions.shape[1]


def _write_group(g: h5py.Group, rec: SceneRecord) -> None:
    def put(name, data, dtype, units=None):
        ds = g.create_dataset(name, data=np.asarray(data, dtype=dtype))
        if units:
            ds.attrs["units"] = units

    put("positions", rec.positions, np.float32, "m")
    put("velocities", rec.velocities, np.float32, "m/s")
    put("frame_times", rec.frame_times, np.float64, "s")
    put("body_index", rec.body_index, np.int16)
    put("viscosity", rec.viscosity, np.float32, "solver coefficient (Standard viscosity)")
    put("density", rec.density, np.float32, "kg/m^3")
    put("boundary/positions", rec.boundary_positions, np.float32, "m")
    put("boundary/normals", rec.boundary_normals, np.float32)
    for k, v in rec.attrs.items():
        # The JSON attributes that ``ParticleFile.attrs`` decodes go back as JSON text.
        g.attrs[k] = json.dumps(v) if k in JSON_ATTRS and not isinstance(v, str) else v


def _atomic_h5(path: Path):
    tmp = path.with_name(path.name + ".partial")
    return tmp, h5py.File(tmp, "w")


def _abandon(tmp: Path, f: h5py.File, path: Path, e: BaseException):
    """Drop a temporary whose write failed, keep the previous ``path``, and re-raise; a
    write the OS refused (HDF5 reports it as a RuntimeError carrying the errno) becomes
    the ``OSError`` it was, naming ``path``."""
    with contextlib.suppress(Exception):
        f.close()
    tmp.unlink(missing_ok=True)
    m = re.search(r"errno = (\d+)", str(e)) if isinstance(e, (RuntimeError, OSError)) else None
    if m:
        n = int(m.group(1))
        raise OSError(n, os.strerror(n), str(path)) from e
    raise e


def _finish(tmp: Path, f: h5py.File, path: Path) -> None:
    try:
        f.flush()
        f.close()
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as e:  # a full disk at the last moment: the previous file stays
        _abandon(tmp, f, path, e)


def _root_attrs(f: h5py.File, split: str) -> None:
    f.attrs["format"] = FORMAT_NAME
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["split"] = split


def write_scene_file(
    path: Path, split: str, rec: SceneRecord | None = None, failed: tuple[str, dict] | None = None
) -> None:
    """Write one scene (or one failure record) to its own file, atomically."""
    path = Path(path)
    tmp, f = _atomic_h5(path)
    try:
        _root_attrs(f, split)
        if rec is not None:
            _write_group(f.create_group(rec.name), rec)
        if failed is not None:
            name, attrs = failed
            g = f.create_group(f"failed/{name}")
            for k, v in attrs.items():
                g.attrs[k] = v
    except BaseException as e:
        _abandon(tmp, f, path, e)
    _finish(tmp, f, path)


def assemble_split(scene_files: Iterable[Path], path: Path, split: str) -> tuple[int, int]:
    """Merge per-scene files into one split file, atomically. Returns (ok, failed)."""
    path = Path(path)
    tmp, f = _atomic_h5(path)
    n_ok = n_failed = 0
    try:
        _root_attrs(f, split)
        for sf in sorted(scene_files):
            with h5py.File(sf, "r") as src:
                for name in src:
                    if name == "failed":
                        for fname in src["failed"]:
                            src.copy(src[f"failed/{fname}"], f.require_group("failed"), name=fname)
                            n_failed += 1
                    else:
                        src.copy(src[name], f, name=name)
                        n_ok += 1
        f.attrs["n_scenes"] = n_ok
        f.attrs["n_failed"] = n_failed
    except BaseException as e:
        _abandon(tmp, f, path, e)
    _finish(tmp, f, path)
    return n_ok, n_failed


_SCENE_ARRAYS = {  # name: its axes (T frames, N particles, M boundary particles, 3 = xyz)
    "positions": "TN3",
    "velocities": "TN3",
    "frame_times": "T",
    "body_index": "N",
    "viscosity": "N",
    "density": "N",
    "boundary/positions": "M3",
    "boundary/normals": "M3",
}


def _scene_problem(g) -> str | None:
    """What is structurally wrong with one scene group (metadata only, cheap), or None."""
    if not isinstance(g, h5py.Group):
        return "not a group"
    sizes: dict[str, int] = {}
    for name, axes in _SCENE_ARRAYS.items():
        d = g.get(name)
        if not isinstance(d, h5py.Dataset):
            return f"no dataset {name!r}"
        if d.dtype.kind not in "fiu":
            return f"{name} holds {d.dtype}, not numbers"
        if len(d.shape) != len(axes):
            return f"{name} has shape {d.shape}, expected [{', '.join(axes)}]"
        for n, a in zip(d.shape, axes, strict=True):
            if a == "3":
                if n != 3:
                    return f"{name} has shape {d.shape}; its last axis must be 3 (x, y, z)"
            elif sizes.setdefault(a, n) != n:
                return f"{name} has shape {d.shape}, which disagrees with the other arrays"
    if sizes["T"] < 1 or sizes["N"] < 1:
        return f"{sizes['T']} frames of {sizes['N']} particles"
    for key in ("particle_radius", "dt"):
        v = g.attrs.get(key)
        try:
            v = float(v)
        except (TypeError, ValueError):
            return f"attribute {key} is {v!r}, not a number"
        if not (math.isfinite(v) and v > 0):
            return f"attribute {key} is {v}; it must be a positive number"
    return None


def finite_or_raise(arr: np.ndarray, what: str) -> np.ndarray:
    """``arr`` unchanged if every value is finite, else a ``DatasetError`` naming ``what``."""
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise DatasetError(f"{what}: {bad} values are NaN or infinite; regenerate the data")
    return arr


class ParticleFile:
    """Read access to one split file, with checks that name what is wrong.

    >>> with ParticleFile("data/train.h5") as pf:
    ...     rec = pf.read(pf.scenes[0])
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such file; generate it with `liphys generate`")
        if self.path.is_dir():
            raise DatasetError(f"{self.path} is a folder; pass one split file such as train.h5")
        try:
            self.f = h5py.File(self.path, "r")
        except OSError as e:
            raise DatasetError(
                f"{self.path}: cannot be read as HDF5 ({e}); the file is truncated or is not "
                "HDF5 — regenerate it (`liphys generate` resumes and rewrites missing splits)"
            ) from e
        fmt = self.f.attrs.get("format")
        if fmt != FORMAT_NAME:
            self.f.close()
            raise DatasetError(
                f"{self.path}: an HDF5 file but not a liphys particle dataset "
                f"(format attribute {fmt!r}, expected {FORMAT_NAME!r})"
            )
        ver = int(self.f.attrs.get("format_version", -1))
        if ver > FORMAT_VERSION:
            self.f.close()
            raise DatasetError(
                f"{self.path}: format version {ver} is newer than this liphys reads "
                f"({FORMAT_VERSION}); upgrade liphys"
            )
        try:
            self.split = str(self.f.attrs.get("split", ""))
            self.scenes = sorted(k for k in self.f.keys() if k != "failed")
            failed = self.f.get("failed")
            self.failed = sorted(failed.keys()) if isinstance(failed, h5py.Group) else []
            for name in self.scenes:
                why = _scene_problem(self.f[name])
                if why:
                    raise DatasetError(
                        f"{self.path}: scene {name!r} is damaged ({why}); regenerate"
                    )
        except DatasetError:
            self.f.close()
            raise
        except (OSError, KeyError, TypeError, ValueError, RuntimeError) as e:
            self.f.close()
            raise DatasetError(
                f"{self.path}: damaged split file ({type(e).__name__}: {e}); regenerate it"
            ) from e

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        self.f.close()

    def group(self, name: str) -> h5py.Group:
        if name not in self.scenes:
            hint = " (it failed; see /failed)" if name in self.failed else ""
            raise DatasetError(f"{self.path}: no scene {name!r}{hint}")
        return self.f[name]

    def attrs(self, name: str) -> dict:
        g = self.group(name)
        out = {}
        for k, v in g.attrs.items():
            out[k] = v.item() if isinstance(v, np.generic) else v
        for k in JSON_ATTRS:
            if k in out:
                out[k] = json.loads(out[k])
        return out

    def failure(self, name: str) -> dict:
        return dict(self.f[f"failed/{name}"].attrs)

    def read(self, name: str) -> SceneRecord:
        g = self.group(name)
        where = f"{self.path}: scene {name!r}"
        try:
            return SceneRecord(
                name=name,
                positions=finite_or_raise(g["positions"][()], f"{where} positions"),
                velocities=finite_or_raise(g["velocities"][()], f"{where} velocities"),
                frame_times=g["frame_times"][()],
                body_index=g["body_index"][()],
                viscosity=g["viscosity"][()],
                density=g["density"][()],
                boundary_positions=g["boundary/positions"][()],
                boundary_normals=g["boundary/normals"][()],
                attrs=self.attrs(name),
            )
        except (KeyError, OSError, TypeError, ValueError) as e:
            raise DatasetError(f"{self.path}: scene {name!r} is damaged ({e}); regenerate") from e


def split_frames(path) -> int:
    """The frames of a split file's scenes (the fewest, where they differ), from the
    datasets' shapes alone: no positions are read."""
    with ParticleFile(path) as pf:
        if not pf.scenes:
            raise DatasetError(f"{path}: holds no scenes")
        return min(int(pf.group(s)["positions"].shape[0]) for s in pf.scenes)
