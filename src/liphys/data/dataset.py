"""Torch datasets over particle split files.

``ParticleWindows`` yields training windows: ``k`` input frames and the ``m`` frames
that follow (the paper's Stage A uses k=2, m=2; the visual stage 5 from 5).
``ParticleSequences`` yields whole scenes for rollouts and evaluation.

Scenes differ in particle count, so a batch is a list of samples (``collate_scenes``).
Files are opened lazily in each DataLoader worker process.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from liphys.data.h5 import ParticleFile, finite_or_raise
from liphys.errors import ConfigError, DatasetError


class _SplitFiles:
    def __init__(self, paths):
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise DatasetError("no split files given")
        self._open: dict[Path, ParticleFile] = {}
        self._pid = os.getpid()
        self.index: list[tuple[int, str, int]] = []  # (file, scene, n_frames)
        for i, p in enumerate(self.paths):
            with ParticleFile(p) as pf:
                for s in pf.scenes:
                    self.index.append((i, s, int(pf.group(s)["positions"].shape[0])))
        if not self.index:
            raise DatasetError(f"{', '.join(map(str, self.paths))}: no successful scenes")

    def file(self, i: int) -> ParticleFile:
        if os.getpid() != self._pid:  # forked DataLoader worker: reopen, never share handles
            self._open, self._pid = {}, os.getpid()
        p = self.paths[i]
        if p not in self._open:
            self._open[p] = ParticleFile(p)
        return self._open[p]

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_open"] = {}
        return d


def _static(g) -> dict:
    return {
        "body_index": torch.from_numpy(g["body_index"][()].astype(np.int64)),
        "viscosity": torch.from_numpy(g["viscosity"][()]),
        "density": torch.from_numpy(g["density"][()]),
        "box": torch.from_numpy(g["boundary/positions"][()]),
        "box_normals": torch.from_numpy(g["boundary/normals"][()]),
        "particle_radius": float(g.attrs["particle_radius"]),
        "dt": float(g.attrs["dt"]),
    }


class ParticleWindows(Dataset):
    """Windows of ``k`` input and ``m`` target frames from every scene.

    Each item: ``pos_in, vel_in [k, N, 3]``, ``pos_out, vel_out [m, N, 3]`` (float32,
    m and m/s), per-particle ``viscosity, density, body_index [N]``, the container's
    ``box, box_normals [M, 3]``, ``particle_radius``, ``dt``, ``scene`` and ``start``
    (index of the first input frame). Viscosity and density are there for Sys-ID
    baselines; models that must not see the hidden physics simply ignore them.
    """

    def __init__(self, paths, k: int = 2, m: int = 2, stride: int = 1, max_start: int = 0):
        """``max_start > 0``: only windows whose first frame comes before that frame."""
        if k < 1 or m < 0 or stride < 1 or max_start < 0:
            raise ConfigError(
                f"windows need k >= 1, m >= 0, stride >= 1, max_start >= 0 (got {k}, {m}, "
                f"{stride}, {max_start})"
            )
        self.files = _SplitFiles(paths)
        self.k, self.m = k, m
        self.items: list[tuple[int, str, int]] = []
        for fi, scene, t in self.files.index:
            last = t - (k + m) + 1
            for s in range(0, min(last, max_start) if max_start else last, stride):
                self.items.append((fi, scene, s))
        if not self.items:
            raise DatasetError(f"no scene has {k + m} frames for a window of {k}+{m}")

    def __len__(self) -> int:
        return len(self.items)

    def log_viscosity_weights(self) -> torch.Tensor:
        """A drawing weight per window, ``mean(1 / nu)`` over its scene's particles: on a
        dataset whose viscosities are uniform in [lo, hi] (Appendix C.1) the drawn windows'
        viscosities are then log-uniform, so every factor of 2 in nu is seen as often."""
        per_scene: dict[tuple[int, str], float] = {}
        for fi, scene, _ in self.items:
            if (fi, scene) not in per_scene:
                nu = self.files.file(fi).group(scene)["viscosity"][()]
                if not (np.isfinite(nu).all() and (nu > 0).all()):
                    raise DatasetError(
                        f"{self.files.paths[fi]}: scene {scene!r} has a viscosity that is not "
                        "positive; a log-viscosity draw needs nu > 0 (draw windows uniformly)"
                    )
                per_scene[fi, scene] = float(np.mean(1.0 / nu))
        return torch.tensor(
            [per_scene[fi, scene] for fi, scene, _ in self.items], dtype=torch.float64
        )

    def n_particles(self, i: int) -> int:
        """Fluid particles of item ``i``'s scene, without reading its frames."""
        fi, scene, _ = self.items[i]
        return int(self.files.file(fi).group(scene)["positions"].shape[1])

    def first_frame(self, i: int) -> torch.Tensor:
        """Item ``i``'s scene's first frame of positions ``[N, 3]``."""
        fi, scene, _ = self.items[i]
        where = f"{self.files.paths[fi]}: scene {scene!r}"
        pos = self.files.file(fi).group(scene)["positions"][0]
        pos = finite_or_raise(pos, f"{where} positions")
        return torch.from_numpy(pos)

    def __getitem__(self, i: int) -> dict:
        fi, scene, s = self.items[i]
        g = self.files.file(fi).group(scene)
        where = f"{self.files.paths[fi]}: scene {scene!r}"
        try:
            pos = finite_or_raise(g["positions"][s : s + self.k + self.m], f"{where} positions")
            vel = finite_or_raise(g["velocities"][s : s + self.k + self.m], f"{where} velocities")
        except OSError as e:
            raise DatasetError(f"{where} cannot be read ({e}); regenerate") from e
        pos, vel = torch.from_numpy(pos), torch.from_numpy(vel)
        return {
            "pos_in": pos[: self.k],
            "vel_in": vel[: self.k],
            "pos_out": pos[self.k :],
            "vel_out": vel[self.k :],
            **_static(g),
            "scene": scene,
            "start": s,
        }


class ParticleSequences(Dataset):
    """Whole scenes: ``pos, vel [T, N, 3]``, ``frame_times [T]`` plus the static fields
    of ``ParticleWindows`` and the scene's ``attrs`` (spec, bodies, solver)."""

    def __init__(self, paths):
        self.files = _SplitFiles(paths)

    def __len__(self) -> int:
        return len(self.files.index)

    def __getitem__(self, i: int) -> dict:
        fi, scene, _ = self.files.index[i]
        pf = self.files.file(fi)
        g = pf.group(scene)
        return {
            "pos": torch.from_numpy(finite_or_raise(g["positions"][()], f"{scene} positions")),
            "vel": torch.from_numpy(finite_or_raise(g["velocities"][()], f"{scene} velocities")),
            "frame_times": torch.from_numpy(g["frame_times"][()]),
            **_static(g),
            "scene": scene,
            "attrs": pf.attrs(scene),
        }


def collate_scenes(batch: list[dict]) -> list[dict]:
    """Keep a batch as a list: scenes have different particle counts."""
    return list(batch)
