"""A container of the user's own: a closed triangle mesh (Wavefront OBJ) that the fluid
lives inside.

It offers what the built-in containers offer (:class:`liphys.scenes.Container`): the
fluid domain's test with a wall margin, the solver's mesh, and boundary particles at
about ``2 r`` spacing with unit normals pointing into the fluid. Plain numpy and scipy:

* **Inside**: the generalised winding number (the solid angles of all triangles seen
  from the point, over 4 pi), robust to slightly open seams; a point is in the fluid
  domain when it is above 1/2 and at least the margin from every triangle.
* **Boundary particles**: area-weighted random points on the triangles, thinned by dart
  throwing (12 candidates per point wanted) to a minimum spacing of ``1.5 r``, which
  leaves about one point per ``(2 r)^2`` of wall, the density of the built-in boxes'
  face grids (tested). Normals are the triangles' own, turned inwards.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liphys.errors import ConfigError

MIN_SPACING = 1.5
"""Dart-throwing spacing in particle radii: from 12 candidates per (2 r)^2 it keeps
about one point per (2 r)^2, the built-in walls' density."""


def read_obj(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``[V, 3]`` and triangles ``[F, 3]`` (polygons fanned) of an OBJ file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such mesh file")
    verts, faces = [], []
    for no, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "v":
                verts.append([float(t) for t in tok[1:4]])
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) for t in tok[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
        except (ValueError, IndexError):
            raise ConfigError(f"{path}:{no}: cannot read {line.strip()!r} as OBJ") from None
    v, f = np.asarray(verts, float).reshape(-1, 3), np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0:
        raise ConfigError(f"{path}: has no faces; a container mesh must be a closed surface")
    if f.min() < 0 or f.max() >= len(v):
        raise ConfigError(f"{path}: a face refers to a vertex that does not exist")
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{path}: has non-finite vertex coordinates")
    return v, f


def _edges(f: np.ndarray) -> np.ndarray:
    """The directed edges ``[3F, 2]`` of triangles ``[F, 3]``, edge k of every triangle
    after edge k - 1 of all of them (so edge ``i`` belongs to triangle ``i % F``)."""
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])


def _closed(f: np.ndarray) -> bool:
    """Every edge shared by exactly two triangles, in opposite directions."""
    e = _edges(f)
    fwd = {tuple(x) for x in e.tolist()}
    return len(fwd) == len(e) and all((b, a) in fwd for a, b in fwd)


def _rows(tri: np.ndarray) -> int:
    """Points per chunk, so that a chunk's [points, triangles, 3] arrays stay ~10 MB."""
    return max(1, 400_000 // max(len(tri), 1))


def winding_number(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Generalised winding number of each point ``[N, 3]`` with respect to triangles
    ``[F, 3, 3]`` (van Oosterom and Strackee's solid angle): 1 inside, 0 outside."""
    out = np.empty(len(points))
    chunk = _rows(tri)
    for s in range(0, len(points), chunk):
        a = tri[None, :, 0] - points[s : s + chunk, None]
        b = tri[None, :, 1] - points[s : s + chunk, None]
        c = tri[None, :, 2] - points[s : s + chunk, None]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("nfi,nfi->nf", a, b) * lc
            + np.einsum("nfi,nfi->nf", b, c) * la
            + np.einsum("nfi,nfi->nf", c, a) * lb
        )
        out[s : s + chunk] = 2 * np.arctan2(num, den).sum(1) / (4 * np.pi)
    return out


def distance_to_triangles(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Unsigned distance of each point ``[N, 3]`` to the nearest of triangles ``[F, 3, 3]``
    (closest point by the barycentric regions of Ericson's Real-Time Collision Detection)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    out = np.empty(len(points))
    chunk = _rows(tri)
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None]
        ap, bp, cp = p - a, p - b, p - c
        d1, d2 = (ap * ab).sum(-1), (ap * ac).sum(-1)
        d3, d4 = (bp * ab).sum(-1), (bp * ac).sum(-1)
        d5, d6 = (cp * ab).sum(-1), (cp * ac).sum(-1)
        va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
        with np.errstate(divide="ignore", invalid="ignore"):
            den = va + vb + vc
            v = np.where(den != 0, vb / den, 0.0)
            w = np.where(den != 0, vc / den, 0.0)
            # Regions, last assignment wins, from the interior outwards to the vertices.
            tv = np.clip(d1 / (d1 - d3), 0, 1)  # edge ab
            tw = np.clip(d2 / (d2 - d6), 0, 1)  # edge ac
            tbc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)  # edge bc
        v0, w0 = v, w
        edge_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        edge_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        edge_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        v0 = np.where(edge_ab, tv, v0)
        w0 = np.where(edge_ab, 0.0, w0)
        v0 = np.where(edge_ac, 0.0, v0)
        w0 = np.where(edge_ac, tw, w0)
        v0 = np.where(edge_bc, 1 - tbc, v0)
        w0 = np.where(edge_bc, tbc, w0)
        at_a, at_b, at_c = (d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (d6 >= 0) & (d5 <= d6)
        v0 = np.where(at_a, 0.0, np.where(at_b, 1.0, np.where(at_c, 0.0, v0)))
        w0 = np.where(at_a, 0.0, np.where(at_b, 0.0, np.where(at_c, 1.0, w0)))
        q = a + v0[..., None] * ab + w0[..., None] * ac
        out[s : s + chunk] = np.sqrt(((p - q) ** 2).sum(-1)).min(1)
    return out


@dataclass(frozen=True)
class MeshContainer:
    """The inside of a closed triangle mesh (faces wound either way: they are turned to
    face outwards). ``name`` is the OBJ file's path, which is what files record."""

    name: str
    vertices: np.ndarray = field(repr=False)
    faces: np.ndarray = field(repr=False)
    pillar_radius: float = 0.0  # the built-in containers' field: no pillar

    @classmethod
    def from_obj(cls, path) -> MeshContainer:
        v, f = read_obj(path)
        if not _closed(f):
            raise ConfigError(
                f"{path}: not a closed, consistently wound surface (every edge must join "
                "exactly two triangles); the fluid must have an inside to live in"
            )
        tri = v[f]
        vol = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
        if abs(vol) < 1e-12:
            raise ConfigError(f"{path}: encloses no volume")
        if vol < 0:  # wound inwards: turn the faces so their normals point out
            f = f[:, ::-1].copy()
        return cls(str(path), v, f)

    @property
    def lo(self) -> tuple[float, float, float]:
        return tuple(float(x) for x in self.vertices.min(0))

    @property
    def hi(self) -> tuple[float, float, float]:
        return tuple(float(x) for x in self.vertices.max(0))

    @property
    def centre_xz(self) -> np.ndarray:
        return 0.5 * (np.asarray(self.lo) + np.asarray(self.hi))[[0, 2]]

    @property
    def triangles(self) -> np.ndarray:
        return self.vertices[self.faces]

    def inside(self, p: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of points ``[N, 3]`` in the fluid domain at least ``margin`` from walls
        (a negative margin admits points that far outside)."""
        p = np.asarray(p, float).reshape(-1, 3)
        lo, hi = np.asarray(self.lo) - max(-margin, 0), np.asarray(self.hi) + max(-margin, 0)
        ok = np.all((p >= lo) & (p <= hi), axis=1)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            return ok
        tri = self.triangles
        inner = winding_number(p[idx], tri) > 0.5
        if margin != 0:
            d = distance_to_triangles(p[idx], tri)
            inner = (inner & (d >= margin)) if margin > 0 else (inner | (d <= -margin))
        ok[idx] = inner
        return ok

    def feature_edges(self, angle_deg: float = 30.0) -> np.ndarray:
        """Edges ``[E, 2, 3]`` whose two triangles' normals differ by more than
        ``angle_deg`` (what a drawing of the container shows: a box's 12 edges, a
        cylinder's rims)."""
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        owner = np.tile(np.arange(len(self.faces)), 3)
        key = np.sort(_edges(self.faces), axis=1)
        order = np.lexsort((key[:, 1], key[:, 0]))
        key, owner = key[order], owner[order]
        # In a closed mesh every edge appears twice, next to each other once sorted.
        first, second = key[0::2], owner[1::2]
        cos = np.einsum("ij,ij->i", n[owner[0::2]], n[second])
        sharp = first[cos < np.cos(np.radians(angle_deg))]
        return self.vertices[sharp]

    def fingerprint(self) -> str:
        h = hashlib.sha1(np.ascontiguousarray(self.vertices, np.float64).tobytes())
        h.update(np.ascontiguousarray(self.faces, np.int64).tobytes())
        return h.hexdigest()[:10]

    def meshes(self) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
        """The solver's one wall: the mesh, its volume map inverted (fluid inside)."""
        return [(f"mesh_{self.fingerprint()}", self.vertices, self.faces, True)]

    def boundary_particles(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Points on the walls (about one per ``(2 r)^2``, at least ``1.5 r`` apart) and
        unit normals into the fluid, ``[M, 3]`` each; the same for the same mesh and
        radius every time."""
        from scipy.spatial import cKDTree

        if not np.isfinite(radius) or radius <= 0:
            raise ConfigError(f"particle radius must be positive, got {radius!r}")
        tri = self.triangles
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = 0.5 * np.linalg.norm(cross, axis=1)
        keep = area > 0
        tri, cross, area = tri[keep], cross[keep], area[keep]
        rng = np.random.default_rng(int(self.fingerprint(), 16) % 2**32)
        n = int(np.ceil(12 * area.sum() / (2 * radius) ** 2)) + 8
        which = rng.choice(len(tri), size=n, p=area / area.sum())
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1
        u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
        t = tri[which]
        cand = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
        # Dart throwing: keep a candidate unless a kept one is closer than the spacing.
        d = MIN_SPACING * radius
        tree = cKDTree(cand)
        taken = np.zeros(n, bool)
        blocked = np.zeros(n, bool)
        for i in range(n):
            if blocked[i]:
                continue
            taken[i] = True
            blocked[tree.query_ball_point(cand[i], d)] = True
        normals = -cross[which[taken]] / (2 * area[which[taken]])[:, None]
        return cand[taken], normals


def is_mesh_path(name: str) -> bool:
    """Whether a container name is a mesh file rather than a built-in container."""
    return isinstance(name, str) and name.lower().endswith(".obj")
