"""Pictures and animations of particle scenes, for a person to look at."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from liphys.data.files import write_bytes_atomic
from liphys.data.h5 import ParticleFile, SceneRecord
from liphys.errors import DatasetError
from liphys.scenes import make_container
from liphys.scenes.containers import CONTAINER_NAMES

_COLOURS = np.array([[0.12, 0.47, 0.71], [0.89, 0.47, 0.12], [0.17, 0.63, 0.17], [0.58, 0.4, 0.74]])


def _write_gif(out: Path, frames: list, duration_ms: float) -> None:
    """An animated GIF, written atomically (a killed command leaves no torn file)."""
    import imageio.v3 as iio

    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=duration_ms, loop=0)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out, data)


def _save(fig, out: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    # a tight box grows the canvas to every title (a 3D axes' titles can stand above it)
    fig.savefig(
        buf, dpi=110, format=out.suffix.lstrip(".") or "png", bbox_inches="tight", pad_inches=0.1
    )
    plt.close(fig)
    write_bytes_atomic(out, buf.getvalue())
    return out


def split_files(path: Path) -> list[Path]:
    """The split files of a dataset folder, or the one file given."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset folder or file")
    files = sorted(path.glob("*.h5"))
    if not files:
        raise DatasetError(f"{path}: holds no split files (*.h5); generation may be unfinished")
    return files


def load_scenes(
    path: Path, split: str | None = None, scenes: list[str] | None = None, limit: int = 4
) -> list[SceneRecord]:
    """Records of ``scenes`` (default: the first ``limit``) from a dataset folder or file;
    a name given twice is read once."""
    scenes = list(dict.fromkeys(scenes)) if scenes else scenes
    files = split_files(path)
    if split is not None:
        files = [f for f in files if f.stem == split]
        if not files:
            raise DatasetError(f"{path}: no split {split!r}")
    out = []
    for f in files:
        with ParticleFile(f) as pf:
            names = scenes if scenes else pf.scenes
            for n in names:
                if n in pf.scenes:
                    out.append(pf.read(n))
                if len(out) >= (len(scenes) if scenes else limit):
                    return out
    if not out:
        raise DatasetError(f"{path}: none of the scenes {scenes} found")
    return out


def _polyline(segments) -> list[np.ndarray]:
    """Line pieces ``[k, 3]`` (x, y, z) as one NaN-separated polyline in the axes' order
    (x, z, y): one artist for all of them, which a 3D axes draws many times faster than
    one artist a piece."""
    gap = np.full((1, 3), np.nan)
    pts = np.concatenate([np.concatenate([np.asarray(s, float), gap]) for s in segments])
    return [pts[:, 0], pts[:, 2], pts[:, 1]]


def _box_edges(lo, hi) -> list[np.ndarray]:
    """The 12 edges of the box ``lo``-``hi``, each ``[2, 3]``."""
    edges = []
    for a in range(3):
        for u in (lo, hi):
            for v in (lo, hi):
                p0 = np.zeros(3)
                b, d = [k for k in range(3) if k != a]
                p0[b], p0[d] = u[b], v[d]
                p1 = p0.copy()
                p0[a], p1[a] = lo[a], hi[a]
                edges.append(np.stack([p0, p1]))
    return edges


def _draw_box(ax, lo, hi) -> None:
    ax.plot(*_polyline(_box_edges(lo, hi)), color="0.6", lw=0.6)


def _draw_container(ax, container: str) -> None:
    c = make_container(container)
    lo, hi = np.asarray(c.lo), np.asarray(c.hi)
    _draw_box(ax, lo, hi)
    if c.pillar_radius > 0:
        t = np.linspace(0, 2 * np.pi, 40)
        x = c.centre_xz[0] + c.pillar_radius * np.cos(t)
        z = c.centre_xz[1] + c.pillar_radius * np.sin(t)
        rings = [np.stack([x, np.full_like(t, y), z], 1) for y in (lo[1], hi[1])]
        ax.plot(*_polyline(rings), color="0.4", lw=0.8)


def _draw_mesh(ax, name):
    """Draw a mesh container's feature edges and return it; None when ``name`` is no
    readable mesh."""
    from liphys.errors import ConfigError
    from liphys.scenes.mesh_container import is_mesh_path

    if not is_mesh_path(name):
        return None
    try:
        mesh = make_container(name)
    except ConfigError:
        return None
    edges = [np.stack([a, b]) for a, b in mesh.feature_edges()]
    if edges:
        ax.plot(*_polyline(edges), color="0.6", lw=0.6)
    return mesh


_TITLE_Y = 1.08
"""A 3D panel's title height (in axes heights) given rather than found: matplotlib looks
for tick labels to clear at every draw, a quarter of a picture's time, and these axes
are drawn without any (1.08: where it found the title for them)."""


def _scatter(ax, rec: SceneRecord, k: int):
    """Frame ``k`` of ``rec`` in ``ax``, with its walls. Returns the points' artist and
    whether the axes' box is the same at every frame (not so for a bare fluid)."""
    p = rec.positions[k]
    col = _COLOURS[rec.body_index % len(_COLOURS)]
    size = max(0.5, 4000.0 / max(len(p), 1))
    points = ax.scatter(
        p[:, 0], p[:, 2], p[:, 1], s=min(size, 8.0), c=col, depthshade=True, linewidths=0
    )
    fixed = True
    name = rec.attrs.get("container")
    if isinstance(name, str) and name in CONTAINER_NAMES:
        _draw_container(ax, name)
        lo, hi = np.array([-1.0, 0.0, -1.0]), np.array([1.0, 2.5, 1.0])
    elif (mesh := _draw_mesh(ax, name)) is not None:  # a user's mesh, where it still is
        lo, hi = np.asarray(mesh.lo), np.asarray(mesh.hi)
    else:  # a file made elsewhere: its own boundary particles' box, or the fluid's
        fixed = len(rec.boundary_positions) > 0
        walls = rec.boundary_positions if fixed else rec.positions[k]
        lo, hi = walls.min(0), walls.max(0)
        _draw_box(ax, lo, hi)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[2], hi[2])
    ax.set_zlim(lo[1], hi[1])
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-6)[[0, 2, 1]]))
    ax.view_init(elev=18, azim=-60)
    ax.set_axis_off()
    return points, fixed


def _animate(ax, rec: SceneRecord, k: int, points):
    """Frame ``k`` of an animation: the last frame's ``points`` moved, where the axes' box
    stays (drawing the axes anew each frame costs several times more), else drawn anew.
    Returns the artist to move next frame (None: draw anew)."""
    if points is not None:
        p = rec.positions[k]
        points._offsets3d = (p[:, 0], p[:, 2], p[:, 1])
        return points
    ax.cla()
    points, fixed = _scatter(ax, rec, k)
    return points if fixed else None


def _properties(body: dict) -> str:
    """``ρ=… ν=…`` of one body, or what is not known (a learned fluid's)."""
    rho, nu = body.get("density", float("nan")), body.get("viscosity", float("nan"))
    if not (np.isfinite(rho) and np.isfinite(nu)):
        return "properties hidden"
    return f"ρ={rho:.0f} ν={nu:.3f}"


def show_picture(records: list[SceneRecord], out: Path, n_cols: int = 5) -> Path:
    """A grid: one row per scene, ``n_cols`` frames evenly spread over its duration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(2.6 * n_cols, 2.9 * len(records)))
    for i, rec in enumerate(records):
        ks = np.linspace(0, rec.n_frames - 1, n_cols).round().astype(int)
        for j, k in enumerate(ks):
            ax = fig.add_subplot(len(records), n_cols, i * n_cols + j + 1, projection="3d")
            _scatter(ax, rec, int(k))
            title = f"t = {rec.frame_times[k]:.2f} s"
            if j == 0:
                info = rec.attrs.get("bodies") or []
                info = json.loads(info) if isinstance(info, str) else info
                bodies = "+".join(str(b.get("body", "?")) for b in info) or "fluid"
                props = ", ".join(_properties(b) for b in info)
                title = f"{rec.name}: {bodies} ({rec.n_particles} p)\n{props}\n{title}"
            ax.set_title(title, fontsize=7, y=_TITLE_Y)
    return _save(fig, out)


def response_figure(report: dict) -> bytes:
    """PNG of a response report: the one-to-one error against the frame for every model
    beside the truth's neighbouring-viscosity spread and floor, and per start each
    model's ν-extreme spread beside the truth's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = report["truth"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    frames = np.arange(len(t["floor_curve_mm"]))
    a.plot(frames, t["spread_neighbour_curve_mm"], "k-", lw=2, label="truth: neighbouring ν")
    a.plot(frames, t["floor_curve_mm"], "k:", lw=2, label="truth: start moved 0.5 mm")
    for name, m in report["models"].items():
        a.plot(frames, m["error_curve_mm"], label=f"{name} at the true ν")
    a.axvline(report["n_given"] - 1, color="0.7", lw=0.8)
    a.set_xlabel("frame")
    a.set_ylabel("one-to-one distance (mm)")
    a.set_title("error against what viscosity does", fontsize=9)
    a.legend(fontsize=7)
    n = len(report["starts"])
    x = np.arange(n)
    w = 0.8 / (1 + len(report["models"]))
    b.bar(x, t["spread_extreme_mm"], w, color="k", label="truth")
    for j, (name, m) in enumerate(report["models"].items()):
        b.bar(x + (j + 1) * w, m["response_mm"], w, label=name)
    v = report["viscosities"]
    b.set_xticks(x + 0.4 - w / 2, [s.replace("start_", "") for s in report["starts"]])
    b.set_xlabel("start")
    b.set_ylabel(f"ν {v[0]:g} vs ν {v[-1]:g} (mm)")
    b.set_title("response: rollout at the lowest ν against at the highest", fontsize=9)
    b.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def show_animation(rec: SceneRecord, out: Path, fps: float = 25.0, max_frames: int = 100) -> Path:
    """An animated GIF of one scene (every frame, or a subsample to ``max_frames``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = np.linspace(0, rec.n_frames - 1, min(rec.n_frames, max_frames)).round().astype(int)
    frames = []
    fig = plt.figure(figsize=(4, 4))
    ax, points = fig.add_subplot(projection="3d"), None
    for k in ks:
        points = _animate(ax, rec, int(k), points)
        ax.set_title(f"{rec.name}  t = {rec.frame_times[k]:.2f} s", fontsize=8, y=_TITLE_Y)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    out = Path(out)
    _write_gif(out, frames, 1000.0 / fps)
    return out


def show_comparison(
    truth: list[SceneRecord], preds: list[SceneRecord], out: Path, n_cols: int = 5
) -> Path:
    """Rollouts under their ground truth: per scene a row of the truth, then a row for
    each prediction of that scene (several methods' rollouts of one scene share its
    truth row), at the same frames, spread over the shortest of them. A ``.gif`` ``out``
    animates the first scene, its truth and its predictions side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = {r.name: r for r in truth}
    missing = [p.name for p in preds if p.name not in by_name]
    if missing:
        raise DatasetError(f"no ground truth for the rollouts {missing}; give their test split")
    groups: dict[str, list[SceneRecord]] = {}
    for p in preds:
        groups.setdefault(p.name, []).append(p)
    if Path(out).suffix.lower() == ".gif":
        name, first = next(iter(groups.items()))
        panels = [(by_name[name], "truth")] + [(p, p.attrs.get("method", "model")) for p in first]
        return side_by_side_animation(panels, Path(out))
    n_rows = sum(1 + len(g) for g in groups.values())
    fig = plt.figure(figsize=(2.6 * n_cols, 2.9 * n_rows))
    row = 0
    for name, group in groups.items():
        t = by_name[name]
        n = min(r.n_frames for r in (t, *group))
        ks = np.linspace(0, n - 1, n_cols).round().astype(int)
        rows = [(t, "truth")] + [(p, p.attrs.get("method", "model")) for p in group]
        for rec, label in rows:
            for j, k in enumerate(ks):
                ax = fig.add_subplot(n_rows, n_cols, row * n_cols + j + 1, projection="3d")
                _scatter(ax, rec, int(k))
                title = f"t = {t.frame_times[k]:.2f} s"
                if j == 0:
                    title = f"{t.name}: {label}\n{title}"
                ax.set_title(title, fontsize=7, y=_TITLE_Y)
            row += 1
    return _save(fig, out)


def side_by_side_animation(panels: list[tuple[SceneRecord, str]], out: Path) -> Path:
    """An animated GIF of scenes side by side (e.g. the truth and two models), one panel
    each, as many frames as the shortest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = []
    fig = plt.figure(figsize=(4 * len(panels), 4))
    axes = [fig.add_subplot(1, len(panels), c + 1, projection="3d") for c in range(len(panels))]
    points = [None] * len(panels)
    times = panels[0][0].frame_times
    for k in range(min(rec.n_frames for rec, _ in panels)):
        for c, ((rec, label), ax) in enumerate(zip(panels, axes, strict=True)):
            points[c] = _animate(ax, rec, k, points[c])
            ax.set_title(f"{label}  t = {times[k]:.2f} s", fontsize=8, y=_TITLE_Y)
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    _write_gif(out, frames, 40.0)
    return out


def plot_training(runs: list[Path], out: Path, smooth: int = 50) -> Path:
    """Training curves of Stage A runs (their ``log.csv``): the position term and, for
    latent models, the KL term, each a running mean over ``smooth`` iterations."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for run in runs:
        log = Path(run) / "log.csv"
        if not log.is_file():
            raise DatasetError(f"{run}: no log.csv; is it a run folder of liphys train?")
        with open(log) as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            continue
        step = np.array([int(r["step"]) for r in rows])
        for ax, key in zip(axes, ("position", "kl"), strict=True):
            vals = [r[key] for r in rows]
            if not all(vals):
                continue
            v = np.array(vals, dtype=float)
            k = max(1, min(smooth, len(v)))
            mean = np.convolve(v, np.ones(k) / k, mode="valid")
            ax.plot(step[k - 1 :], mean, label=Path(run).name)
    axes[0].set_title("position term of Eq. 2 (running mean)")
    axes[1].set_title("KL(posterior || prior) (running mean)")
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.set_yscale("log")
        if ax.lines:
            ax.legend(fontsize=8)
    return _save(fig, out)


def show_video(
    video,
    out: Path,
    frame: int = 0,
    n_views: int = 4,
    renders: list[np.ndarray] | None = None,
    render_label: str = "PhysNeRF",
    particles: np.ndarray | None = None,
    particles_label: str = "estimated particles",
) -> Path:
    """A grid over views of one frame: the video's images, then (when given) the
    renderer's images of the same views, then particles projected into the views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from liphys.cameras import project
    from liphys.data.video import VideoFolder

    v = video if isinstance(video, VideoFolder) else VideoFolder(video)
    views = v.frames[frame][:n_views]
    gt = v.composite(frame)[: len(views)]
    rows = [("ground truth", gt)]
    if renders is not None:
        rows.append((render_label, renders[: len(views)]))
    if particles is not None:
        rows.append((particles_label, None))
    fig, axes = plt.subplots(
        len(rows), len(views), figsize=(2.6 * len(views), 2.6 * len(rows)), squeeze=False
    )
    for r, (label, imgs) in enumerate(rows):
        for k, view in enumerate(views):
            ax = axes[r, k]
            if imgs is not None:
                ax.imshow(np.clip(imgs[k], 0, 1))
            else:
                ax.imshow(0.35 + 0.65 * np.clip(gt[k], 0, 1))
                uv, front = project(particles, view.c2w, view.intr)
                ax.scatter(uv[front, 0] - 0.5, uv[front, 1] - 0.5, s=2, c="crimson", lw=0)
                ax.set_xlim(-0.5, view.intr.w - 0.5)
                ax.set_ylim(view.intr.h - 0.5, -0.5)
            ax.set_xticks([])
            ax.set_yticks([])
            if k == 0:
                ax.set_ylabel(label)
            if r == 0:
                ax.set_title(view.path.name, fontsize=8)
    fig.suptitle(f"{v.path.name}, frame {frame}")
    return _save(fig, out)


def animate_video(video, out: Path, n_views: int = 4, fps: float = 25.0) -> Path:
    """A GIF of a video folder: its first ``n_views`` views side by side over time."""

    from liphys.data.video import VideoFolder

    v = video if isinstance(video, VideoFolder) else VideoFolder(video)
    frames = []
    for t in range(v.n_frames):
        rgb = v.composite(t)[:n_views]
        frames.append((np.concatenate(list(rgb), 1).clip(0, 1) * 255).astype(np.uint8))
    out = Path(out)
    _write_gif(out, frames, 1000.0 / fps)
    return out
