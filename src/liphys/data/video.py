"""Multi-view videos: a folder of RGBA PNGs with a NeRF/D-NeRF ``transforms.json``.

Layout written by ``liphys generate video`` (and read from any tool that follows the
convention, Blender's NeRF exporters included)::

    VIDEO/transforms.json   camera_angle_x, fl_x, fl_y, cx, cy, w, h,
                            frames[]: file_path, transform_matrix (camera-to-world,
                            OpenGL axes), time (D-NeRF: 0 at the first frame, 1 at the last)
    VIDEO/scene.json        what a user knows: particle_radius, bounds [lo, hi],
                            container, fps, background
    VIDEO/images/*.png      RGBA, straight alpha

Frames sharing a ``time`` are the views of one instant. Per-frame ``fl_x`` / ``fl_y`` /
``cx`` / ``cy`` / ``camera_angle_x`` override the global intrinsics. ``file_path`` is
relative to the folder and may omit ``.png`` (as NeRF's synthetic scenes do).
Ground-truth particles of synthetic videos are kept outside this folder.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liphys.cameras import Intrinsics, check_rigid, project
from liphys.data.files import write_json_atomic
from liphys.errors import DatasetError

TRANSFORMS = "transforms.json"
SCENE = "scene.json"


@dataclass(frozen=True)
class View:
    """One image of a video: its file, camera and intrinsics."""

    path: Path
    c2w: np.ndarray
    intr: Intrinsics


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a video folder needs {TRANSFORMS} and {SCENE}")
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(obj, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level")
    return obj


MAX_PIXELS = 64_000_000
"""Images larger than this (8k x 8k) are refused rather than read."""


def _number(v, what: str, positive: bool = True) -> float:
    """``v`` as a finite float (and > 0 when ``positive``), else a ``DatasetError``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DatasetError(f"{what} is {v!r}; expected a number")
    x = float(v)
    if not math.isfinite(x) or (positive and x <= 0):
        raise DatasetError(f"{what} is {v!r}; expected a finite{' positive' * positive} number")
    return x


def _angle(v, what: str) -> float:
    x = _number(v, what)
    if x >= math.pi:
        raise DatasetError(f"{what} is {v!r}; a field of view is in (0, pi) radians")
    return x


def _array(v, what: str) -> np.ndarray:
    """A nested list of numbers as a finite float64 array, else a ``DatasetError``."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise DatasetError(f"{what}: not an array of numbers ({e})") from e
    if not np.isfinite(a).all():
        raise DatasetError(f"{what}: holds NaN or infinite values")
    return a


def _read_image(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    try:
        return np.asarray(iio.imread(path))
    except (OSError, ValueError, SyntaxError) as e:  # truncated or not an image
        raise DatasetError(f"{path}: not a readable image ({e})") from e


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.size  # (w, h)
    except (OSError, UnidentifiedImageError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable image ({e})") from e


MASK_TOLERANCE = 0.06
"""How far (max over RGB, in [0, 1]) a pixel's colour may lie from a plain background
and still be background, when a video's images have no alpha (``VideoFolder.masks``)."""


def image_border(images: np.ndarray) -> np.ndarray:
    """The outermost ring of pixels of images ``[V, h, w, ...]``, as ``[V, 2(h + w), ...]``."""
    return np.concatenate([images[:, 0], images[:, -1], images[:, :, 0], images[:, :, -1]], axis=1)


def over_background(rgba, background):
    """Straight-alpha RGBA ``[..., 4]`` composited over a plain RGB background (numpy
    arrays or torch tensors, both of one kind)."""
    a = rgba[..., 3:]
    return rgba[..., :3] * a + background * (1 - a)


def _to_rgba(raw: np.ndarray, path: Path) -> np.ndarray:
    """An 8- or 16-bit grey, grey + alpha, RGB or RGBA image as RGBA float32 in [0, 1]."""
    scale = 65535.0 if raw.dtype == np.uint16 else 255.0
    im = raw.astype(np.float32) / scale
    if im.ndim == 2:
        im = im[..., None]
    if im.ndim == 3 and im.shape[-1] in (1, 2):  # grey, grey + alpha
        im = np.concatenate([np.repeat(im[..., :1], 3, -1), im[..., 1:]], -1)
    if im.ndim == 3 and im.shape[-1] == 3:
        im = np.concatenate([im, np.ones_like(im[..., :1])], -1)
    if im.ndim != 3 or im.shape[-1] != 4:
        raise DatasetError(f"{path}: {list(raw.shape)} is not a grey, RGB or RGBA image")
    return im


class VideoFolder:
    """A checked multi-view video. ``frames[t]`` lists the views at the t-th time.

    Every check names the file at fault: missing images, images whose size differs from
    the intrinsics, camera matrices that are not rigid, frames without ``time``, and
    instants at which no camera sees the scene bounds.
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"{self.path}: no such video folder")
        try:
            self._load()
        except (TypeError, ValueError, KeyError, AttributeError, IndexError, OverflowError) as e:
            # A value of the wrong kind that no named check below caught: still say where.
            raise DatasetError(
                f"{self.path}: {TRANSFORMS} or {SCENE} holds a value of the wrong kind "
                f"({type(e).__name__}: {e})"
            ) from e

    def _load(self) -> None:
        tf_path = self.path / TRANSFORMS
        tf = _read_json(tf_path)
        scene_path = self.path / SCENE
        self.scene = _read_json(scene_path)
        for key in ("particle_radius", "bounds"):
            if key not in self.scene:
                raise DatasetError(f"{scene_path}: missing {key!r}")
        self.radius = _number(self.scene["particle_radius"], f"{scene_path}: particle_radius")
        b = _array(self.scene["bounds"], f"{scene_path}: bounds")
        if b.shape != (2, 3) or not np.all(b[1] > b[0]):
            raise DatasetError(f"{scene_path}: bounds must be [[x,y,z], [x,y,z]], lo < hi")
        lo, hi = b[0], b[1]
        self.bounds = (lo, hi)
        self.fps = _number(self.scene.get("fps", 50.0), f"{scene_path}: fps")
        bg = _array(self.scene.get("background", [1.0, 1.0, 1.0]), f"{scene_path}: background")
        if bg.shape != (3,) or bg.min() < 0 or bg.max() > 1:
            raise DatasetError(f"{scene_path}: background must be [r, g, b] in [0, 1]")
        self.background = bg.astype(np.float32)

        frames = tf.get("frames")
        if not isinstance(frames, list) or not frames:
            raise DatasetError(f"{tf_path}: no frames")
        by_time: dict[float, list[View]] = {}
        size = None
        missing = []
        root = Path(os.path.normpath(self.path))
        for i, fr in enumerate(frames):
            where = f"{tf_path}: frames[{i}]"
            if not isinstance(fr, dict):
                raise DatasetError(f"{where} is {type(fr).__name__}, not an object")
            if "time" not in fr:
                raise DatasetError(
                    f"{where} ({fr.get('file_path', '?')}) has no 'time'; a video needs the "
                    "D-NeRF 'time' of every image (0 at the first frame, 1 at the last)"
                )
            if "file_path" not in fr or "transform_matrix" not in fr:
                raise DatasetError(f"{where} needs 'file_path' and 'transform_matrix'")
            fp = fr["file_path"]
            if not isinstance(fp, str) or not fp.strip() or "\0" in fp:
                raise DatasetError(f"{where}: file_path {fp!r} is not a file name")
            img = self.path / fp
            # Lexically: a name in the JSON may not climb out of the folder; links the
            # folder itself holds (liphys learn's view of a bare NeRF folder) are followed.
            if Path(fp).is_absolute() or not Path(os.path.normpath(img)).is_relative_to(root):
                raise DatasetError(
                    f"{where}: file_path {fp!r} leaves the video folder; images must be "
                    "inside it, named relative to it"
                )
            t = _number(fr["time"], f"{where}: time", positive=False)
            if img.suffix.lower() != ".png" and not img.is_file():
                img = img.with_name(img.name + ".png")
            if not img.is_file():
                missing.append(str(img))
                continue
            c2w = _array(fr["transform_matrix"], f"{where}: transform_matrix")
            why = check_rigid(c2w)
            if why:
                raise DatasetError(
                    f"{where} ({img.name}): transform_matrix {why}; it must be a rigid "
                    "camera-to-world transform"
                )
            if c2w.shape == (3, 4):
                c2w = np.vstack([c2w, [0, 0, 0, 1]])
            w, h = _image_size(img)
            if size is None and (w * h > MAX_PIXELS):
                raise DatasetError(f"{img}: {w}x{h} is larger than liphys reads")
            if size is None:
                size = (w, h)
            elif (w, h) != size:
                raise DatasetError(
                    f"{img}: image is {w}x{h} but earlier images are {size[0]}x{size[1]}; "
                    "all views must have one size"
                )
            intr = self._intrinsics(tf, fr, w, h, where)
            by_time.setdefault(t, []).append(View(img, c2w, intr))
        if missing:
            more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
            raise DatasetError(
                f"{tf_path}: {len(missing)} image(s) missing: {', '.join(missing[:3])}{more}"
            )
        self.times = sorted(by_time)
        self.frames = [by_time[t] for t in self.times]
        self.size = size
        centre = 0.5 * (lo + hi)
        for t, views in zip(self.times, self.frames, strict=True):
            if not any(self._sees(v, centre) for v in views):
                raise DatasetError(
                    f"{tf_path}: no camera at time {t} looks at the scene bounds' centre "
                    f"{centre.round(3).tolist()} (first image {views[0].path.name}); check the "
                    "camera matrices (OpenGL axes: the camera looks down -z) and scene.json"
                )

    @staticmethod
    def _intrinsics(tf: dict, fr: dict, w: int, h: int, where: str) -> Intrinsics:
        """Intrinsics of one image: the frame's own keys override the file's; a frame's
        ``camera_angle_x`` overrides a global ``fl_x``."""
        own_fov = "camera_angle_x" in fr and "fl_x" not in fr
        d = {k: v for k, v in tf.items() if not (own_fov and k in ("fl_x", "fl_y"))}
        d.update(fr)
        if "fl_x" in d:
            fx = _number(d["fl_x"], f"{where}: fl_x")
            fy = _number(d.get("fl_y", fx), f"{where}: fl_y")
        elif "camera_angle_x" in d:
            fx = 0.5 * w / math.tan(0.5 * _angle(d["camera_angle_x"], f"{where}: camera_angle_x"))
            fy = (
                0.5 * h / math.tan(0.5 * _angle(d["camera_angle_y"], f"{where}: camera_angle_y"))
                if ("camera_angle_y" in d)
                else fx
            )
        else:
            raise DatasetError(f"{where}: no intrinsics (camera_angle_x or fl_x)")
        cx = _number(d.get("cx", 0.5 * w), f"{where}: cx", positive=False)
        cy = _number(d.get("cy", 0.5 * h), f"{where}: cy", positive=False)
        for k, size in (("w", w), ("h", h)):
            if k in d and _number(d[k], f"{where}: {k}") != size:
                raise DatasetError(
                    f"{where}: {k} = {d[k]} in the file but the image is {w}x{h}; resize the "
                    "images or fix w/h"
                )
        return Intrinsics(fx, fy, cx, cy, w, h)

    @staticmethod
    def _sees(v: View, point: np.ndarray) -> bool:
        uv, front = project(point[None], v.c2w, v.intr)
        u, vv = uv[0]
        return bool(front[0]) and 0 <= u <= v.intr.w and 0 <= vv <= v.intr.h

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def images(self, t: int) -> np.ndarray:
        """RGBA ``[V, h, w, 4]`` float32 in [0, 1] of frame ``t`` (alpha 1 when absent)."""

        arr = np.stack([_to_rgba(_read_image(v.path), v.path) for v in self.frames[t]])
        if not np.any(arr[..., 3] > 0.5):
            raise DatasetError(
                f"{self.frames[t][0].path.parent}: no view of frame {t} shows the fluid (every "
                f"pixel of {', '.join(v.path.name for v in self.frames[t][:3])}... is transparent)"
            )
        return arr

    def masks(self, t: int, tol: float = MASK_TOLERANCE, rgba=None) -> np.ndarray:
        """The fluid's mask ``[V, h, w]`` in [0, 1] in frame ``t``: the images' alpha
        where they have one; otherwise keyed on the video's plain background (a pixel is
        fluid as far as its colour lies over ``tol`` from the background, over a ramp of
        ``tol``). Images with neither, whose border is not the background colour, are
        refused by name: nothing says there which pixels are fluid. ``rgba``: frame
        ``t``'s images, where the caller has read them already."""
        rgba = self.images(t) if rgba is None else rgba
        alpha = rgba[..., 3]
        if np.any(alpha < 1.0 - 1e-6):
            return alpha
        d = np.abs(rgba[..., :3] - self.background).max(-1)
        border = image_border(d)
        plain = float(np.mean(border <= tol))
        if plain < 0.9:
            bg = [round(float(x), 3) for x in self.background]
            raise DatasetError(
                f"{self.frames[t][0].path.parent}: the images of frame {t} have no alpha and "
                f"only {plain:.0%} of their border is the background colour {bg}, so no mask "
                "of the fluid can be keyed from them; give RGBA images (alpha 0 off the "
                "fluid), or set scene.json's background to the plain colour behind it, or "
                "learn with --loss photometric"
            )
        return np.clip((d - tol) / tol, 0.0, 1.0).astype(np.float32)

    def composite(self, t: int) -> np.ndarray:
        """RGB ``[V, h, w, 3]`` of frame ``t`` over the video's plain background."""
        return over_background(self.images(t), self.background)


def write_video_metadata(
    folder: Path,
    intr: Intrinsics,
    views: list[tuple[str, np.ndarray, float]],
    scene: dict,
) -> None:
    """Write ``transforms.json`` (``views``: ``(file_path, c2w, time)``) and ``scene.json``."""
    tf = {
        "camera_angle_x": intr.camera_angle_x,
        "fl_x": intr.fl_x,
        "fl_y": intr.fl_y,
        "cx": intr.cx,
        "cy": intr.cy,
        "w": intr.w,
        "h": intr.h,
        "frames": [
            {"file_path": p, "transform_matrix": np.asarray(m).tolist(), "time": float(t)}
            for p, m, t in views
        ],
    }
    write_json_atomic(folder / SCENE, scene)
    write_json_atomic(folder / TRANSFORMS, tf)


class VideoImages:
    """A torch ``Dataset`` of a video's images, one item per (frame, view), frame-major.

    Items: ``rgba [h, w, 4]`` float32 in [0, 1], ``c2w [4, 4]``, ``intrinsics``
    ``[fl_x, fl_y, cx, cy]``, ``time`` (D-NeRF), ``frame`` and ``view`` indices.
    """

    def __init__(self, video):
        self.video = video if isinstance(video, VideoFolder) else VideoFolder(video)
        self.index = [
            (t, v) for t, views in enumerate(self.video.frames) for v in range(len(views))
        ]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        import torch

        t, v = self.index[i]
        view = self.video.frames[t][v]
        im = _to_rgba(_read_image(view.path), view.path)
        k = view.intr
        return {
            "rgba": torch.from_numpy(im),
            "c2w": torch.from_numpy(view.c2w).float(),
            "intrinsics": torch.tensor([k.fl_x, k.fl_y, k.cx, k.cy], dtype=torch.float32),
            "time": float(self.video.times[t]),
            "frame": t,
            "view": v,
        }
