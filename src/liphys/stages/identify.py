"""Identification from particles: the viscosity a frozen Sys-ID simulator must be given
to reproduce observed particles (``liphys learn PARTICLES --method sysid`` and the
identification figures of ``liphys evaluate response``)."""

from __future__ import annotations

import math

import numpy as np
import torch

from liphys.errors import ConfigError
from liphys.models.simulator import batched_rollout


def per_frame_one_to_one(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """Mean distance between corresponding particles of ``a, b [T, N, 3]``, per frame, m."""
    return torch.linalg.vector_norm(a.double() - b.double(), dim=-1).mean(-1).numpy()


def rollout_item(seq: dict) -> dict:
    """What ``Simulator.rollout`` reads of a scene."""
    return {k: seq[k] for k in ("pos", "vel", "box", "box_normals", "viscosity", "density",
                                "particle_radius", "body_index", "scene")}  # fmt: skip


def identify_viscosity(
    model,
    seqs: list[dict],
    n_given: int = 2,
    grid: int = 13,
    refine: int = 7,
    progress=None,
    density: float | None = None,
    error=None,
) -> list[float]:
    """The viscosity a Sys-ID ``model`` is given that makes its rollout of each scene of
    ``seqs`` (``ParticleSequences`` items) closest, one-to-one over every frame after the
    given ones, to that scene: a log-spaced grid over the model's training range, then a
    finer grid around each scene's best point, then a parabola through the best point
    and its two neighbours in log ν (kept inside the bracket). The rollouts of a round
    run as one batch. The scenes' own viscosity and density are never read: every
    particle is given ``density`` (default: the geometric middle of the model's range,
    which does not change a single fluid's motion). ``error(pred, i)``: the error of a
    rollout ``pred [T, N, 3]`` of scene ``i`` to minimise instead (default: the
    one-to-one distance over the frames after the given ones)."""
    from liphys.models.config import VISCOSITY_READERS

    if model.config.kind not in VISCOSITY_READERS:
        raise ConfigError(
            f"identifying a viscosity needs a Sys-ID model (one that reads it), not a "
            f"{model.config.kind!r} one"
        )
    lo, hi = (math.log(x) for x in model.config.viscosity_range)
    if density is None:
        density = math.sqrt(model.config.density_range[0] * model.config.density_range[1])
    centres = [np.linspace(lo, hi, grid) for _ in seqs]
    best = []
    for round_, width in enumerate((None, (hi - lo) / (grid - 1))):
        cands = centres if round_ == 0 else [_around(c, width, refine, lo, hi) for c in best]
        items = []
        for s, cs in zip(seqs, cands, strict=True):
            for c in cs:
                it = rollout_item(s)
                it["viscosity"] = torch.full_like(s["viscosity"], math.exp(float(c)))
                it["density"] = torch.full_like(s["density"], float(density))
                items.append(it)
        steps = int(items[0]["pos"].shape[0]) - n_given
        preds = batched_rollout(model, items, n_given, steps, sample=False, progress=progress)
        best = []
        k = 0
        for i, (s, cs) in enumerate(zip(seqs, cands, strict=True)):
            if error is None:
                errs = np.array(
                    [per_frame_one_to_one(preds[k + j][n_given:], s["pos"][n_given:]).mean()
                     for j in range(len(cs))]
                )  # fmt: skip
            else:
                errs = np.array([float(error(preds[k + j], i)) for j in range(len(cs))])
            k += len(cs)
            best.append(_best_point(cs, errs, parabola=round_ == 1))
    return [math.exp(x) for x in best]


def _around(x: float, width: float, n: int, lo: float, hi: float) -> np.ndarray:
    """The refining round's ``n`` points from ``x - width`` to ``x + width``, in [lo, hi]."""
    return np.clip(np.linspace(x - width, x + width, n), lo, hi)


def _best_point(xs, errs, parabola: bool) -> float:
    """The ``xs`` of the lowest ``errs``; with ``parabola``, moved to the vertex of the
    parabola through it and its two neighbours (kept between them)."""
    j = int(np.argmin(errs))
    x = float(xs[j])
    if parabola and 0 < j < len(xs) - 1:
        y0, y1, y2 = errs[j - 1 : j + 2]
        den = y0 - 2 * y1 + y2
        if den > 0:
            h = float(xs[j + 1] - xs[j])
            x = float(np.clip(x + 0.5 * h * (y0 - y2) / den, xs[j - 1], xs[j + 1]))
    return x


def bracket_search(f, lo: float, hi: float, grid: int = 13, refine: int = 7):
    """The minimum of a scalar ``f`` over [lo, hi] by ``identify_viscosity``'s search:
    ``grid`` even values, ``refine`` more around the best, a parabola through the best
    three. Returns ``(x, [(x, f(x)), ...])``, every point tried, the result last."""
    xs = np.linspace(lo, hi, grid)
    tried = [(float(x), float(f(float(x)))) for x in xs]
    x = _best_point(xs, np.array([e for _, e in tried]), parabola=False)
    xs = _around(x, (hi - lo) / (grid - 1), refine, lo, hi)
    errs = np.array([float(f(float(c))) for c in xs])
    tried += list(zip(xs.tolist(), errs.tolist(), strict=True))
    x = _best_point(xs, errs, parabola=True)
    tried.append((x, float(f(x))))
    return x, tried
