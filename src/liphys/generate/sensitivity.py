"""How much each hidden property moves SPlisHSPlasH's trajectories.

Under SPlisHSPlasH's Standard (kinematic) viscosity a single fluid's density only
rescales particle masses, so density 500 and 2000 give the same motion; viscosity
changes it strongly. Density matters once two fluids of different density share a
container (the denser sinks). This report measures all three against the solver's
run-to-run noise, on one scene per comparison.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liphys.data.files import write_bytes_atomic, write_json_atomic
from liphys.errors import LiphysError
from liphys.presets import GeneratePreset
from liphys.scenes import make_body
from liphys.scenes.scene import BodyPlacement, SceneSpec, place_bodies
from liphys.sph.runner import SceneFailure, SceneResult, SolverRunner
from liphys.sph.settings import SolverSettings


@dataclass
class Comparison:
    name: str
    mean_mm: float  # mean over frames and particles of |x_a - x_b|
    final_mm: float  # the same at the last frame
    height_mm: float  # max over frames of |mean height a - mean height b|
    ke_rel: float  # max over frames of |KE_a - KE_b| / max KE_a (per unit mass)


def _drop(r: float, frames: int, fps: float, bodies: list[BodyPlacement], modes, bottom):
    place_bodies(np.random.default_rng(0), "box", bodies, r, modes, max_bottom=bottom)
    return SceneSpec("sensitivity", "box", r, bodies, n_frames=frames, fps=fps)


def _compare(name, a: SceneResult, b: SceneResult) -> Comparison:
    d = np.linalg.norm(a.positions.astype(np.float64) - b.positions, axis=2)
    ha = a.positions[..., 1].mean(1)
    hb = b.positions[..., 1].mean(1)
    kea = 0.5 * np.sum(a.velocities.astype(np.float64) ** 2, axis=2).mean(1)
    keb = 0.5 * np.sum(b.velocities.astype(np.float64) ** 2, axis=2).mean(1)
    return Comparison(
        name,
        float(1e3 * d.mean()),
        float(1e3 * d[-1].mean()),
        float(1e3 * np.abs(ha - hb).max()),
        float(np.abs(kea - keb).max() / kea.max()),
    )


def sensitivity_report(
    preset: GeneratePreset,
    out: Path | None = None,
    frames: int | None = None,
    cache_dir: Path | None = None,
    workers: int = 2,
) -> tuple[list[Comparison], str]:
    """Run the comparisons and return them with a Markdown table (also written to ``out``)."""
    r = preset.particle_radius
    fps = preset.fps
    frames = frames or min(preset.n_frames, 75)
    cuboid = make_body("cuboid", size=(0.6, 0.9, 0.6)).params()
    half = make_body("cuboid", size=(0.6, 0.45, 0.6)).params()

    def one(nu, rho, vel=(1.0, 0.0, 0.5)):
        return _drop(
            r,
            frames,
            fps,
            [BodyPlacement("cuboid", cuboid, nu, rho, velocity=list(vel))],
            ["centre"],
            0.8,
        )

    def two(rho_top, rho_bottom, nu=0.05):
        bottom = BodyPlacement("cuboid", half, nu, rho_bottom)
        top = BodyPlacement("cuboid", half, nu, rho_top)
        place_bodies(np.random.default_rng(0), "box", [bottom], r, ["centre"], max_bottom=0.0)
        place_bodies(
            np.random.default_rng(0), "box", [top], r, ["centre"], max_bottom=0.45 + 0.15 + 4 * r
        )
        return SceneSpec("sensitivity2", "box", r, [top, bottom], n_frames=frames, fps=fps)

    runs = {
        "base": one(0.1, 1000),
        "repeat": one(0.1, 1000),
        "nu=0.01": one(0.01, 1000),
        "nu=0.4": one(0.4, 1000),
        "rho=500": one(0.1, 500),
        "rho=2000": one(0.1, 2000),
        "two: dense on top": two(2000, 500),
        "two: light on top": two(500, 2000),
        "two: equal": two(1000, 1000),
    }
    runner = SolverRunner(
        SolverSettings(map_cells_per_metre=preset.map_cells_per_metre),
        cache_dir=cache_dir,
        workers=workers,
    )
    runner.prepare(runs.values())
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers) as pool:
        res = dict(zip(runs, pool.map(runner.run, runs.values()), strict=True))
    for k, v in res.items():
        if isinstance(v, SceneFailure):
            raise LiphysError(f"sensitivity run {k!r} failed: {v.error}\n{v.log}")
    comps = [
        _compare("run-to-run noise (same scene twice)", res["base"], res["repeat"]),
        _compare("viscosity 0.01 vs 0.4 (rho 1000)", res["nu=0.01"], res["nu=0.4"]),
        _compare("density 500 vs 2000 (nu 0.1, one fluid)", res["rho=500"], res["rho=2000"]),
        _compare(
            "two fluids: dense on top vs equal densities",
            res["two: dense on top"],
            res["two: equal"],
        ),
        _compare(
            "two fluids: dense on top vs light on top",
            res["two: dense on top"],
            res["two: light on top"],
        ),
    ]
    # Where each fluid of the two-fluid run ends up: does the denser one sink?
    top = res["two: dense on top"]
    h_dense = top.positions[-1][top.body_index == 0, 1].mean()
    h_light = top.positions[-1][top.body_index == 1, 1].mean()
    lines = [
        f"Sensitivity of SPlisHSPlasH DFSPH trajectories (particle radius {r} m, "
        f"{frames} frames at {fps:g} fps, one cuboid drop per run)",
        "",
        "| comparison | mean distance (mm) | last frame (mm) | max mean-height gap (mm) "
        "| max KE gap (rel.) |",
        "|---|---:|---:|---:|---:|",
    ]
    for c in comps:
        lines.append(
            f"| {c.name} | {c.mean_mm:.3f} | {c.final_mm:.3f} | {c.height_mm:.3f} "
            f"| {c.ke_rel:.4f} |"
        )
    lines += [
        "",
        f"Two fluids, dense (2000) dropped on light (500): mean height at the last "
        f"frame {1e3 * h_dense:.0f} mm (dense) vs {1e3 * h_light:.0f} mm (light).",
    ]
    text = "\n".join(lines)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(out / "sensitivity.md", (text + "\n").encode())
        write_json_atomic(
            out / "sensitivity.json",
            [c.__dict__ for c in comps]
            + [{"dense_height_m": float(h_dense), "light_height_m": float(h_light)}],
        )
    return comps, text
