"""Containers: the default box of the particle dataset and the unseen pillar box.

A container is the fluid domain: the inside of a box, minus (for the unseen boundary)
a slender vertical pillar in its centre. It provides triangle meshes for
SPlisHSPlasH's volume maps and, for the learned models, boundary particles on its
walls with unit normals pointing into the fluid domain.

The default box is DeepLagrangianFluids' ``Box.obj`` (x, z in [-1, 1] m, y in [0, 4] m,
+y up), the box the paper's particle dataset follows.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass

import numpy as np

from liphys.errors import ConfigError


@dataclass(frozen=True)
class Container:
    """A box ``[lo, hi]`` with an optional vertical cylinder pillar of ``pillar_radius``
    at the box's horizontal centre, from floor to ceiling."""

    name: str
    lo: tuple[float, float, float] = (-1.0, 0.0, -1.0)
    hi: tuple[float, float, float] = (1.0, 4.0, 1.0)
    pillar_radius: float = 0.0
    pillar_segments: int = 48

    @property
    def centre_xz(self) -> np.ndarray:
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return 0.5 * (lo + hi)[[0, 2]]

    def inside(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of points ``[N, 3]`` in the fluid domain at least ``margin`` from walls."""
        lo = np.asarray(self.lo) + margin
        hi = np.asarray(self.hi) - margin
        ok = np.all((p >= lo) & (p <= hi), axis=1)
        if self.pillar_radius > 0:
            d = np.linalg.norm(p[:, [0, 2]] - self.centre_xz, axis=1)
            ok &= d >= self.pillar_radius + margin
        return ok

    def fingerprint(self) -> str:
        """Short hash of the geometry: names the meshes so caches never mix shapes."""
        key = f"{self.lo}{self.hi}{self.pillar_radius}{self.pillar_segments}"
        return hashlib.sha1(key.encode()).hexdigest()[:10]

    # -- meshes for the solver ------------------------------------------------------
    def meshes(self) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
        """``(name, vertices [V, 3], faces [F, 3], invert)`` per solid wall.

        The box is a closed solid whose volume map is inverted (fluid lives inside);
        the pillar is a closed cylinder, not inverted (fluid lives outside).
        """
        out = [(f"box_{self.fingerprint()}", *_box_mesh(self.lo, self.hi), True)]
        if self.pillar_radius > 0:
            v, f = _cylinder_mesh(
                self.centre_xz, self.pillar_radius, self.lo[1], self.hi[1], self.pillar_segments
            )
            out.append((f"pillar_{self.fingerprint()}", v, f, False))
        return out

    # -- boundary particles for the learned models ------------------------------------
    def boundary_particles(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Points on the walls at spacing 2r and unit normals into the fluid, ``[M, 3]`` each.

        Each box face carries a cell-centred grid, so edges and corners get no
        duplicates; floor and ceiling points under the pillar are dropped, and the
        pillar's side carries rings of points with outward (into-the-fluid) normals.
        """
        if not np.isfinite(radius) or radius <= 0:
            raise ConfigError(f"particle radius must be positive, got {radius!r}")
        d = 2.0 * radius
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        pts, nrm = [], []
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            nu = max(int(np.floor((hi[u] - lo[u]) / d + 1e-9)), 1)
            nv = max(int(np.floor((hi[v] - lo[v]) / d + 1e-9)), 1)
            gu = lo[u] + (np.arange(nu) + 0.5) * (hi[u] - lo[u]) / nu
            gv = lo[v] + (np.arange(nv) + 0.5) * (hi[v] - lo[v]) / nv
            uu, vv = np.meshgrid(gu, gv, indexing="ij")
            for side, sign in ((lo[axis], 1.0), (hi[axis], -1.0)):
                p = np.zeros((uu.size, 3))
                p[:, u], p[:, v], p[:, axis] = uu.ravel(), vv.ravel(), side
                n = np.zeros_like(p)
                n[:, axis] = sign
                pts.append(p)
                nrm.append(n)
        pts, nrm = np.concatenate(pts), np.concatenate(nrm)
        if self.pillar_radius > 0:
            c = self.centre_xz
            keep = np.linalg.norm(pts[:, [0, 2]] - c, axis=1) >= self.pillar_radius
            pts, nrm = pts[keep], nrm[keep]
            n_around = max(int(np.round(2 * np.pi * self.pillar_radius / d)), 6)
            n_up = max(int(np.floor((hi[1] - lo[1]) / d + 1e-9)), 1)
            ang = (np.arange(n_around) + 0.5) * 2 * np.pi / n_around
            ys = lo[1] + (np.arange(n_up) + 0.5) * (hi[1] - lo[1]) / n_up
            aa, yy = np.meshgrid(ang, ys, indexing="ij")
            dirs = np.stack([np.cos(aa.ravel()), np.zeros(aa.size), np.sin(aa.ravel())], 1)
            p = dirs * self.pillar_radius
            p[:, 0] += c[0]
            p[:, 2] += c[1]
            p[:, 1] = yy.ravel()
            pts, nrm = np.concatenate([pts, p]), np.concatenate([nrm, dirs])
        return pts, nrm


def _box_mesh(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )
    # Vertex index = 4*ix + 2*iy + iz; faces wound counter-clockwise seen from outside.
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],  # x = lo
            [4, 6, 7],
            [4, 7, 5],  # x = hi
            [0, 4, 5],
            [0, 5, 1],  # y = lo
            [2, 3, 7],
            [2, 7, 6],  # y = hi
            [0, 2, 6],
            [0, 6, 4],  # z = lo
            [1, 5, 7],
            [1, 7, 3],  # z = hi
        ]
    )
    return v, f


def _cylinder_mesh(c, radius, y0, y1, n) -> tuple[np.ndarray, np.ndarray]:
    ang = np.arange(n) * 2 * np.pi / n
    ring = np.stack([c[0] + radius * np.cos(ang), np.zeros(n), c[1] + radius * np.sin(ang)], 1)
    bottom, top = ring.copy(), ring.copy()
    bottom[:, 1], top[:, 1] = y0, y1
    v = np.concatenate([bottom, top, [[c[0], y0, c[1]], [c[0], y1, c[1]]]])
    cb, ct = 2 * n, 2 * n + 1
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, n + j, j], [i, n + i, n + j]]  # side, outward
        f += [[cb, i, j], [ct, n + j, n + i]]  # caps
    return v, np.asarray(f)


def write_obj(path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a triangle mesh as Wavefront OBJ (1-based indices)."""
    with open(path, "w") as fh:
        for x in vertices:
            fh.write(f"v {x[0]:.9g} {x[1]:.9g} {x[2]:.9g}\n")
        for t in faces:
            fh.write(f"f {t[0] + 1} {t[1] + 1} {t[2] + 1}\n")


_CONTAINERS = {
    "box": Container("box"),
    "pillar": Container("pillar", pillar_radius=0.1),
}
CONTAINER_NAMES = tuple(_CONTAINERS)


def outside_fraction(pos, boundary, radius: float) -> float:
    """The share of particles ``pos [N, 3]`` more than ``radius`` outside the bounding box
    of a container's boundary particles ``boundary [M, 3]`` (fluid that went through a
    wall); 0 where there are no particles or no boundary. Arrays or CPU tensors."""
    pos, boundary = np.asarray(pos), np.asarray(boundary)
    if not len(boundary) or not len(pos):
        return 0.0
    lo, hi = boundary.min(0) - radius, boundary.max(0) + radius
    return float(((pos < lo) | (pos > hi)).any(1).mean())


def make_container(name: str):
    """``box`` (the default box), ``pillar`` (the unseen boundary: the same box with a
    0.1 m radius cylinder in its centre), or the path of a closed ``.obj`` mesh that the
    fluid lives inside (:class:`liphys.scenes.mesh_container.MeshContainer`)."""
    from liphys.scenes.mesh_container import is_mesh_path

    if is_mesh_path(name):
        return _mesh_container(str(name))
    try:
        return _CONTAINERS[name]
    except KeyError:
        raise ConfigError(
            f"unknown container {name!r}; choose one of {', '.join(CONTAINER_NAMES)} "
            "or give a closed mesh as MESH.obj"
        ) from None


def _mesh_container(path: str):
    import os

    try:
        stamp = os.stat(path).st_mtime_ns
    except OSError:
        raise ConfigError(f"container {path}: no such mesh file") from None
    return _read_mesh(path, os.path.abspath(path), stamp)


@functools.lru_cache(maxsize=1)  # one mesh at a time is what a run uses
def _read_mesh(path: str, _where: str, _stamp: int):
    """The mesh of ``path``, read again when its absolute path or mtime changes."""
    from liphys.scenes.mesh_container import MeshContainer

    return MeshContainer.from_obj(path)
