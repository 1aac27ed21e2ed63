"""The first frame's particles from its images (Appendix D.2.3).

1. **Occupancy cache.** A voxel grid over the scene bounds; a voxel stays a candidate
   only while every camera that sees its centre sees the fluid there (alpha > 0.5): the
   visual hull, which is all space the fluid could fill.
2. **Voxel radiance field** in the spirit of DVGO: a density grid and a colour grid,
   trilinearly interpolated and volume rendered, fitted to the first frame's views
   (colour over the known background, plus opacity against the images' alpha). Density
   outside the occupancy cache is fixed at zero.
3. **Occupied voxels**: those whose density makes a voxel-long step at least
   ``grid_threshold`` opaque (0.05: calibrated on training videos, where the truth is
   known; at 0.5 the estimate fell 13-29 % short of the true volume). Density starts
   opaque inside the cache, so the never-seen inside of the fluid stays occupied;
   enclosed holes are filled.
4. **Particles** at the dataset's particle density, one per ``(2 r)^3`` of occupied
   volume (SPlisHSPlasH's sampling): on a ``2 r`` lattice clipped to the occupied
   voxels (``sampling="lattice"``, the default), or drawn uniformly inside them
   (``"random"``, the paper's), then optionally spread apart to an even ``2 r``
   spacing (``"relaxed"``). Velocities are zero.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from liphys.cameras import camera_rays, project, ray_box
from liphys.data.video import VideoFolder, over_background
from liphys.errors import ConfigError, DatasetError
from liphys.models.physnerf import alpha_composite
from liphys.presets import VisualPreset
from liphys.progress import tqdm
from liphys.stages.configs import DEFAULT_SAMPLING, SAMPLINGS


@dataclass
class InitialEstimate:
    positions: np.ndarray
    """Estimated particles ``[N, 3]``, m."""
    occupied: np.ndarray
    """Occupied voxels ``[X, Y, Z]`` bool."""
    hull: np.ndarray
    """The occupancy cache (visual hull) ``[X, Y, Z]`` bool."""
    lo: np.ndarray
    voxel: float
    """Grid origin (corner) and voxel edge, m."""
    radius: float
    stats: dict
    alpha: np.ndarray | None = None
    """The fitted field's voxel-long opacity at every voxel centre ``[X, Y, Z]`` (zero
    outside the occupancy cache's box): ``occupied`` is ``alpha > threshold``, filled."""


def voxel_grid(lo, hi, cells: int) -> tuple[np.ndarray, float, tuple[int, int, int]]:
    """Corner, voxel edge and shape of a grid of cubic voxels covering ``[lo, hi]``."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    h = float((hi - lo).max()) / cells
    shape = tuple(int(max(1, math.ceil(e / h - 1e-9))) for e in (hi - lo))
    return lo, h, shape


def centres(lo, h, shape) -> np.ndarray:
    ii = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return lo + (ii.reshape(-1, 3) + 0.5) * h


def visual_hull(video: VideoFolder, frame: int, lo, h, shape, alpha=None) -> np.ndarray:
    """Voxels seen by at least one camera, and as fluid (alpha > 0.5) by every camera
    that sees them; ``alpha``: the views' masks ``[V, h, w]`` (default: the frame's
    ``VideoFolder.masks``)."""
    if alpha is None:
        alpha = video.masks(frame)
    c = centres(lo, h, shape)
    keep = np.ones(len(c), bool)
    seen = np.zeros(len(c), np.int64)
    for v, view in enumerate(video.frames[frame]):
        uv, front = project(c, view.c2w, view.intr)
        u = np.floor(uv[:, 0]).astype(np.int64)
        w = np.floor(uv[:, 1]).astype(np.int64)
        inside = front & (u >= 0) & (u < view.intr.w) & (w >= 0) & (w < view.intr.h)
        a = np.zeros(len(c))
        a[inside] = alpha[v, w[inside], u[inside]]
        keep &= ~inside | (a > 0.5)
        seen += inside
    return (keep & (seen > 0)).reshape(shape)  # a voxel no camera sees is not evidence


class VoxelField(torch.nn.Module):
    """Density and colour grids over the occupancy cache's box, rendered by ray marching.

    Density starts opaque inside the cache and is zero outside it, so the fit carves
    away what the images show to be empty while the unseen inside of the fluid keeps
    its density.
    """

    def __init__(self, lo, h, shape, hull: np.ndarray):
        super().__init__()
        self.lo = torch.tensor(lo, dtype=torch.float32)
        self.hi = self.lo + torch.tensor(shape, dtype=torch.float32) * h
        self.h = h
        self.density = torch.nn.Parameter(torch.full((1, 1, *shape), 2.0))
        self.colour = torch.nn.Parameter(torch.zeros(1, 3, *shape))
        self.register_buffer("mask", torch.from_numpy(hull.astype(np.float32))[None, None])

    def _sample(self, grid: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        # grid_sample wants (z, y, x) order in [-1, 1] for a [D=X, H=Y, W=Z] volume.
        g = (x - self.lo) / (self.hi - self.lo) * 2 - 1
        g = g[:, [2, 1, 0]].view(1, -1, 1, 1, 3)
        return F.grid_sample(grid, g, align_corners=False).view(grid.shape[1], -1).T

    def alpha_of(self, x: torch.Tensor, step) -> torch.Tensor:
        """Opacity of steps of length ``step`` (m) at points ``x``."""
        sigma = self._sample(F.softplus(self.density) * self.mask, x)[:, 0]
        return 1 - torch.exp(-sigma * step / self.h)

    def forward(self, o, d, background, n_samples: int):
        near, far, hit = ray_box(o, d, self.lo, self.hi)
        u = (torch.arange(n_samples, dtype=o.dtype) + torch.rand(len(o), n_samples)) / n_samples
        t = near[:, None] + (far - near)[:, None] * u
        x = (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3)
        step = ((far - near) / n_samples).repeat_interleave(n_samples)
        alpha = (self.alpha_of(x, step) * hit.repeat_interleave(n_samples)).view(len(o), -1)
        rgb = torch.sigmoid(self._sample(self.colour, x)).view(len(o), n_samples, 3)
        colour, acc, _ = alpha_composite(alpha, rgb, background)
        return colour, acc


def _inside(occupied: np.ndarray, lo, h: float, x: np.ndarray) -> np.ndarray:
    cell = np.floor((x - lo) / h).astype(np.int64)
    ok = np.all((cell >= 0) & (cell < np.asarray(occupied.shape)), axis=1)
    c = np.clip(cell, 0, np.asarray(occupied.shape) - 1)
    return ok & occupied[c[:, 0], c[:, 1], c[:, 2]]


def relax(
    x: np.ndarray, occupied: np.ndarray, lo, h: float, radius: float, iterations: int = 30
) -> np.ndarray:
    """Push particles closer than ``2 r`` apart (half the overlap each, per pair) for a
    number of sweeps; a move that would leave the occupied voxels is not made. Random
    points become evenly spaced, like fluid particles at rest, in the same volume."""
    from scipy.spatial import cKDTree

    x = x.astype(np.float64).copy()
    d0 = 2 * radius
    for _ in range(iterations):
        pairs = cKDTree(x).query_pairs(d0, output_type="ndarray")
        if len(pairs) == 0:
            break
        i, j = pairs[:, 0], pairs[:, 1]
        v = x[i] - x[j]
        dist = np.linalg.norm(v, axis=1, keepdims=True)
        push = 0.5 * (d0 - dist) * v / np.maximum(dist, 1e-9)
        step = np.zeros_like(x)
        np.add.at(step, i, push)
        np.add.at(step, j, -push)
        step = np.clip(step, -0.5 * radius, 0.5 * radius)
        cand = x + step
        ok = _inside(occupied, lo, h, cand)
        x[ok] = cand[ok]
    return x.astype(np.float32)


def sample_particles(
    occupied: np.ndarray, lo, h: float, radius: float, sampling: str, seed: int
) -> np.ndarray:
    """Particles at one per ``(2 r)^3`` inside the occupied voxels: ``random`` (uniform,
    the paper's), ``relaxed`` (random, then spread to an even ``2 r`` spacing) or
    ``lattice`` (a ``2 r`` lattice clipped to the voxels)."""
    if sampling not in SAMPLINGS:
        raise ConfigError(f"unknown sampling {sampling!r}; choose {', '.join(SAMPLINGS)}")
    rng = np.random.default_rng(seed)
    idx = np.argwhere(occupied)
    if sampling in ("random", "relaxed"):
        n = int(round(len(idx) * h**3 / (2 * radius) ** 3))
        pick = idx[rng.integers(len(idx), size=n)]
        x = (lo + (pick + rng.random((n, 3))) * h).astype(np.float32)
        return relax(x, occupied, lo, h, radius) if sampling == "relaxed" else x
    spacing = 2 * radius
    hi = lo + np.asarray(occupied.shape) * h
    axes = [np.arange(a + radius, b, spacing) for a, b in zip(lo, hi, strict=True)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return pts[_inside(occupied, lo, h, pts)].astype(np.float32)


def estimate_initial(
    video,
    preset: VisualPreset,
    frame: int = 0,
    sampling: str = DEFAULT_SAMPLING,
    seed: int = 0,
    progress: bool = True,
) -> InitialEstimate:
    """Estimate the particles of ``frame`` of a video (see the module docstring)."""
    from scipy import ndimage

    t0 = time.perf_counter()
    video = video if isinstance(video, VideoFolder) else VideoFolder(video)
    if not 0 <= frame < video.n_frames:
        raise ConfigError(f"{video.path}: no frame {frame} (it has {video.n_frames})")
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    images = video.images(frame)
    if np.all(images[..., 3] > 0.99):  # no alpha: key the mask on the plain background
        images = images.copy()
        images[..., 3] = video.masks(frame, rgba=images)  # refused where it is not plain
        if np.all(images[..., 3] > 0.99):
            raise DatasetError(
                f"{video.path}: the images of frame {frame} show no background, in alpha or "
                "in the background colour; initial-state estimation needs to see where the "
                "fluid is not"
            )
    lo, h, shape = voxel_grid(*video.bounds, preset.grid_cells)
    hull = visual_hull(video, frame, lo, h, shape, images[..., 3])
    if not hull.any():
        raise DatasetError(
            f"{video.path}: no voxel is seen as fluid by every camera at frame {frame}"
        )
    nz = np.argwhere(hull)
    a, b = np.maximum(nz.min(0) - 1, 0), np.minimum(nz.max(0) + 2, shape)
    sub = hull[a[0] : b[0], a[1] : b[1], a[2] : b[2]]
    field = VoxelField(lo + a * h, h, sub.shape, sub)
    opt = torch.optim.Adam(field.parameters(), lr=0.1)

    views = video.frames[frame]
    rays_o, rays_d = [], []
    for v in views:
        o, d = camera_rays(torch.from_numpy(v.c2w).float(), v.intr)
        rays_o.append(o)
        rays_d.append(d)
    rays_o, rays_d = torch.cat(rays_o), torch.cat(rays_d)
    rgba = torch.from_numpy(images).reshape(-1, 4)
    bg = torch.from_numpy(video.background)
    target = over_background(rgba, bg)
    n_samples = int(max(sub.shape))
    bar = tqdm(range(preset.grid_iterations), desc="initial state", unit="it", disable=not progress)
    for _ in bar:
        sel = torch.randint(len(rays_o), (preset.grid_rays,), generator=gen)
        rgb, acc = field(rays_o[sel], rays_d[sel], bg, n_samples)
        loss = F.mse_loss(rgb, target[sel]) + F.mse_loss(acc, rgba[sel, 3])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.4f}")
    with torch.no_grad():
        c = torch.from_numpy(centres(lo + a * h, h, sub.shape)).float()
        alpha = field.alpha_of(c, h).numpy().reshape(sub.shape)
    full_alpha = np.zeros(shape, np.float32)
    full_alpha[a[0] : b[0], a[1] : b[1], a[2] : b[2]] = alpha * sub  # zero off the cache
    occupied = ndimage.binary_fill_holes(full_alpha > preset.grid_threshold)
    if not occupied.any():
        raise DatasetError(
            f"{video.path}: the radiance field of frame {frame} is empty after fitting; "
            "check that the images' alpha marks the fluid and that scene.json's bounds hold it"
        )
    positions = sample_particles(occupied, lo, h, video.radius, sampling, seed)
    stats = {
        "frame": frame,
        "grid_shape": list(shape),
        "voxel": h,
        "hull_voxels": int(hull.sum()),
        "occupied_voxels": int(occupied.sum()),
        "volume_m3": float(occupied.sum() * h**3),
        "n_particles": int(len(positions)),
        "sampling": sampling,
        "final_loss": float(loss.item()),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return InitialEstimate(positions, occupied, hull, lo, h, video.radius, stats, full_alpha)


def compare_to_truth(est: np.ndarray, truth: np.ndarray, radius: float) -> dict:
    """Volume IoU and mean nearest-particle distances (mm) of two particle sets.

    Each set's volume is the space within ``2 r`` of one of its particles, measured on
    a grid of spacing ``r / 2``; both sets are thickened alike.
    """
    from scipy.spatial import cKDTree

    lo = np.minimum(est.min(0), truth.min(0)) - 3 * radius
    hi = np.maximum(est.max(0), truth.max(0)) + 3 * radius
    step = radius / 2
    axes = [np.arange(a, b, step) for a, b in zip(lo, hi, strict=True)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    te, tt = cKDTree(est), cKDTree(truth)
    in_e = te.query(g, distance_upper_bound=2 * radius)[0] <= 2 * radius
    in_t = tt.query(g, distance_upper_bound=2 * radius)[0] <= 2 * radius
    union = np.count_nonzero(in_e | in_t)
    return {
        "iou": float(np.count_nonzero(in_e & in_t) / max(union, 1)),
        "est_to_true_mm": float(tt.query(est)[0].mean() * 1000),
        "true_to_est_mm": float(te.query(truth)[0].mean() * 1000),
        "n_estimated": int(len(est)),
        "n_true": int(len(truth)),
    }


def write_initial(positions, video: VideoFolder, out, radius: float, frame: int, source: str):
    """``out/initial.h5``: one frame of particles at rest in the video's container."""
    from liphys.data.h5 import SceneRecord, write_scene_file
    from liphys.scenes.containers import make_container

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    positions = np.asarray(positions, np.float32)
    n = len(positions)
    container = video.scene.get("container")
    if container:
        bp, bn = make_container(container).boundary_particles(radius)
    else:
        bp, bn = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    rec = SceneRecord(
        name="initial",
        positions=positions[None],
        velocities=np.zeros((1, n, 3), np.float32),
        frame_times=np.zeros(1),
        body_index=np.zeros(n, np.int16),
        viscosity=np.full(n, np.nan, np.float32),
        density=np.full(n, np.nan, np.float32),
        boundary_positions=bp,
        boundary_normals=bn,
        attrs={
            "particle_radius": radius,
            "container": container or "",
            "n_frames": 1,
            "n_particles": n,
            "fps": video.fps,
            "dt": 1.0 / video.fps,
            "estimated_from": source,
            "frame": frame,
        },
    )
    write_scene_file(out / "initial.h5", "initial", rec)


def write_estimate(est: InitialEstimate, video: VideoFolder, out, truth=None) -> dict:
    """Write ``initial.h5`` (a particle file of one frame), ``occupancy.npz``,
    ``initial.png`` and, last, ``estimate.json`` into ``out``; returns the report."""
    import io

    from liphys.data.files import write_bytes_atomic, write_json_atomic
    from liphys.viz import show_video

    out = Path(out)
    write_initial(est.positions, video, out, est.radius, est.stats["frame"], str(video.path))
    buf = io.BytesIO()
    np.savez_compressed(buf, occupied=est.occupied, hull=est.hull, lo=est.lo, voxel=est.voxel)
    write_bytes_atomic(out / "occupancy.npz", buf.getvalue())
    report = {"estimate": est.stats}
    if truth is not None:
        from liphys.stages.renderer import read_particles

        report["truth"] = str(truth)
        report["comparison"] = compare_to_truth(
            est.positions, read_particles(truth)[est.stats["frame"]], est.radius
        )
    show_video(video, out / "initial.png", frame=est.stats["frame"], particles=est.positions)
    # the report last: a rerun after a kill takes it as the sign that all is written
    write_json_atomic(out / "estimate.json", report)
    return report


BODY_LINK = 3.0
"""Particles closer than this many particle radii belong to one body (``split_bodies``):
1.5 times the ``2 r`` spacing, so a lattice's diagonal neighbours link and a gap of one
missing particle does not."""
BODY_MIN_SHARE = 0.05
"""The least share of the first frame's particles a body may hold; smaller pieces are
strays of the estimate, joined to the nearest body."""


def split_bodies(x0, k: int, radius: float) -> np.ndarray:
    """Each particle's body ``[N]`` (0 .. k-1) for a first frame of ``k`` fluid bodies:
    the connected pieces of the particles (``BODY_LINK``), the ``k`` largest kept and
    numbered from the highest centre down (``twofluid_observed``'s order: the body
    dropped onto the other is body 0), smaller pieces joined to the nearest body. A
    first frame with fewer than ``k`` pieces of ``BODY_MIN_SHARE`` each is refused by
    name: its bodies touch, or it holds fewer; so is one with a further piece of half the
    smallest kept body's size or more (a body more than asked for, not a stray)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    x = np.asarray(x0, np.float64)
    n = len(x)
    if not (isinstance(k, int) and k >= 1):
        raise ConfigError(f"--bodies must be a count of fluid bodies >= 1, got {k!r}")
    if k == 1:
        return np.zeros(n, np.int64)
    pairs = cKDTree(x).query_pairs(BODY_LINK * radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, piece = connected_components(graph, directed=False)
    sizes = np.bincount(piece)
    order = np.argsort(-sizes, kind="stable")
    big = [int(p) for p in order[:k] if sizes[p] >= BODY_MIN_SHARE * n]
    shown = ", ".join(str(int(sizes[p])) for p in order[: k + 1])  # for the errors
    if len(order) > k and sizes[order[k]] >= max(BODY_MIN_SHARE * n, 0.5 * sizes[order[k - 1]]):
        raise ConfigError(
            f"the first frame's {n} particles form more than {k} bodies of at least "
            f"{BODY_MIN_SHARE:.0%} each (the largest pieces: {shown} particles); pass "
            f"--bodies with as many as the video holds"
        )
    if len(big) < k:
        raise ConfigError(
            f"the first frame's {n} particles form {len(big)} connected bod"
            f"{'y' if len(big) == 1 else 'ies'} of at least {BODY_MIN_SHARE:.0%} each (the "
            f"largest pieces: {shown} particles), not the {k} asked for; two fluids are told "
            "apart by the gap between them in the first frame, so learn a video whose "
            "bodies start apart, or leave out --bodies to learn one fluid"
        )
    big.sort(key=lambda p: -float(x[piece == p, 1].mean()))  # highest first
    label = np.full(n, -1, np.int64)
    for j, p in enumerate(big):
        label[piece == p] = j
    stray = label < 0
    if stray.any():
        _, nearest = cKDTree(x[~stray]).query(x[stray])
        label[stray] = label[~stray][nearest]
    return label
