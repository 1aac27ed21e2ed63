"""Ground-truth images: fluid surfaces from particles (splashsurf) rendered with Mitsuba 3.

``reconstruct_surface`` runs splashsurf's reconstruction pipeline with the settings its
documentation recommends for SPlisHSPlasH data (smoothing length 2 r, marching-cubes
cells of 0.5 r, iso-surface threshold 0.6, mesh clean-up, weighted Laplacian smoothing
with 25 iterations, smoothed normals). ``render_views`` renders that mesh from several
cameras as straight-alpha RGBA images on a plain background.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liphys.cameras import Intrinsics
from liphys.errors import ConfigError, LiphysError

MATERIALS = ("dyed", "dielectric")
VARIANTS = ("scalar_rgb", "llvm_ad_rgb")

DYED_COLOUR = (0.08, 0.32, 0.85)
"""Linear RGB base colour of the default dyed-water material."""


@dataclass(frozen=True)
class SurfaceSettings:
    """splashsurf parameters, in multiples of the particle radius where lengths."""

    smoothing_length: float = 2.0
    cube_size: float = 0.5
    iso_surface_threshold: float = 0.6
    mesh_smoothing_iters: int = 25
    normals_smoothing_iters: int = 10


def reconstruct_surface(
    positions: np.ndarray, radius: float, settings: SurfaceSettings = SurfaceSettings()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle mesh ``(vertices [V, 3], faces [F, 3], normals [V, 3])`` of the fluid."""
    import pysplashsurf

    x = np.ascontiguousarray(positions, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ConfigError(f"surface reconstruction needs positions [N, 3], got {list(x.shape)}")
    mesh, _ = pysplashsurf.reconstruction_pipeline(
        x,
        particle_radius=float(radius),
        smoothing_length=settings.smoothing_length,
        cube_size=settings.cube_size,
        iso_surface_threshold=settings.iso_surface_threshold,
        subdomain_grid=True,
        mesh_cleanup=True,
        mesh_smoothing_weights=True,
        mesh_smoothing_iters=settings.mesh_smoothing_iters,
        compute_normals=True,
        normals_smoothing_iters=settings.normals_smoothing_iters,
        multi_threading=False,
    )
    v = np.asarray(mesh.mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.mesh.triangles, dtype=np.int32)
    n = np.asarray(mesh.point_attributes["normals"], dtype=np.float32)
    return v, f, n


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> None:
    """Binary little-endian PLY with per-vertex normals."""
    v = np.ascontiguousarray(np.concatenate([vertices, normals], 1), dtype="<f4")
    f = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, faces
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(v)}\n"
        + "".join(f"property float {k}\n" for k in ("x", "y", "z", "nx", "ny", "nz"))
        + f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as fh:
        fh.write(head.encode())
        fh.write(v.tobytes())
        fh.write(f.tobytes())


LLVM_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
    "/usr/lib/aarch64-linux-gnu/libLLVM-19.so",
    "/usr/lib/llvm-19/lib/libLLVM.so",
)


def _find_llvm() -> str | None:
    if "DRJIT_LIBLLVM_PATH" in os.environ:
        return os.environ["DRJIT_LIBLLVM_PATH"]
    return next((c for c in LLVM_CANDIDATES if Path(c).exists()), None)


def resolve_variant(variant: str) -> str:
    """``auto``: ``llvm_ad_rgb`` when LLVM 19 is installed (about twice as fast at the
    paper's image size), else ``scalar_rgb``."""
    if variant == "auto":
        return "llvm_ad_rgb" if _find_llvm() else "scalar_rgb"
    if variant not in VARIANTS:
        raise ConfigError(
            f"unknown Mitsuba variant {variant!r}; choose auto, {', '.join(VARIANTS)}"
        )
    return variant


def set_variant(variant: str, threads: int | None = None):
    """Import Mitsuba with ``variant``; ``llvm_ad_rgb`` finds Debian's libLLVM 19."""
    variant = resolve_variant(variant)
    if variant.startswith("llvm"):
        lib = _find_llvm()
        if lib is None:
            raise LiphysError(
                "llvm_ad_rgb needs LLVM 19 (Debian's libllvm19; `make setup` installs it) or "
                "DRJIT_LIBLLVM_PATH pointing at a libLLVM; or use --variant scalar_rgb"
            )
        os.environ["DRJIT_LIBLLVM_PATH"] = lib
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(variant)
    if threads is not None:
        dr.set_thread_count(threads)
    return mi


def _material(material: str) -> dict:
    if material == "dyed":
        return {
            "type": "principled",
            "base_color": {"type": "rgb", "value": list(DYED_COLOUR)},
            "roughness": 0.2,
            "specular": 0.5,
        }
    if material == "dielectric":
        return {
            "type": "dielectric",
            "int_ior": 1.33,
            "ext_ior": 1.0,
            "specular_transmittance": {"type": "rgb", "value": [0.55, 0.75, 0.95]},
        }
    raise ConfigError(f"unknown material {material!r}; choose {', '.join(MATERIALS)}")


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    cameras: list[np.ndarray],
    intr: Intrinsics,
    spp: int,
    material: str = "dyed",
    seed: int = 0,
    variant: str = "auto",
) -> list[np.ndarray]:
    """Straight-alpha sRGB RGBA images ``[h, w, 4]`` in [0, 1], one per camera.

    The scene is the mesh under a white sky and a sun from above; pixels that see no
    fluid have alpha 0, so the images composite onto any plain background.
    """
    if abs(intr.fl_x - intr.fl_y) > 1e-6 * intr.fl_x or (intr.cx, intr.cy) != (
        0.5 * intr.w,
        0.5 * intr.h,
    ):
        raise ConfigError(
            "ground-truth renders need square pixels and a centred principal point "
            "(Intrinsics.from_fov)"
        )
    mi = set_variant(variant)
    with tempfile.TemporaryDirectory() as tmp:
        ply = Path(tmp) / "fluid.ply"
        write_ply(ply, vertices, faces, normals)
        base = {
            "type": "scene",
            "integrator": {
                "type": "path",
                "max_depth": 12 if material == "dielectric" else 6,
                "hide_emitters": True,
            },
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.8}},
            "sun": {
                "type": "directional",
                "direction": [0.35, -1.0, 0.25],
                "irradiance": {"type": "rgb", "value": 2.5},
            },
            "fluid": {"type": "ply", "filename": str(ply), "bsdf": _material(material)},
        }
        scene = mi.load_dict(base)
        images = []
        for k, c2w in enumerate(cameras):
            m = np.asarray(c2w, dtype=np.float64)
            eye, fwd, up = m[:3, 3], -m[:3, 2], m[:3, 1]
            sensor = mi.load_dict(
                {
                    "type": "perspective",
                    "fov": math.degrees(intr.camera_angle_x),
                    "fov_axis": "x",
                    "to_world": mi.ScalarTransform4f().look_at(
                        origin=eye.tolist(), target=(eye + fwd).tolist(), up=up.tolist()
                    ),
                    "film": {
                        "type": "hdrfilm",
                        "width": intr.w,
                        "height": intr.h,
                        "pixel_format": "rgba",
                        "rfilter": {"type": "box"},
                    },
                    "sampler": {"type": "independent", "sample_count": int(spp)},
                }
            )
            img = np.array(mi.render(scene, sensor=sensor, seed=seed * 1009 + k), dtype=np.float64)
            rgb, a = img[..., :3], np.clip(img[..., 3:4], 0.0, 1.0)
            # Hidden emitters leave premultiplied colour; store it straight.
            straight = np.where(a > 1e-4, rgb / np.maximum(a, 1e-4), 0.0)
            images.append(np.concatenate([_linear_to_srgb(straight), a], -1).astype(np.float32))
        return images
