"""Identification from particles: the viscosity a frozen Sys-ID simulator must be given
to reproduce observed particles (``liphys learn PARTICLES --method sysid`` and the
identification figures of ``liphys evaluate response``)."""

from __future__ import annotations

import math

import numpy as np
import torch

from liphys.errors import ConfigError
from liphys.models.simulator import batched_rollout

SHOOTING_HORIZON = 10
"""The pieces, in frames, that ``learn PARTICLES --method sysid`` and ``evaluate
response``'s identification fit by (multiple shooting; 0: one rollout). On the response
set's 72 scenes, ``small-sysid-late`` identifies 94 % within a factor 1.3 in pieces of
10 frames and 71 % by one rollout; on 24 of them 58 % in pieces of 5 (the viscosity has
too few frames to show), 96 % in pieces of 15 and 79 % in pieces of 20
(docs/studies/response.md)."""


def check_horizon(horizon) -> int:
    """A multiple-shooting horizon as an int >= 0 (0: one rollout), or a ``ConfigError``
    that says what to give, before any work is done."""
    import operator

    try:
        h = operator.index(horizon)
    except TypeError:
        h = -1
    if h < 0:
        raise ConfigError(f"horizon {horizon!r}: give a count of frames (0: one rollout)")
    return h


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
    horizon: int | None = None,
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
    one-to-one distance over the frames after the given ones). ``horizon``: multiple
    shooting, the frames after the given ones predicted in pieces of ``horizon`` frames,
    each piece from the truth's two frames before it (the first from the given ones), so
    that the error measures how each stretch of motion is reproduced rather than how
    far a splash's divergence has carried the whole rollout (None or 0: one rollout)."""
    from liphys.models.config import VISCOSITY_READERS

    if model.config.kind not in VISCOSITY_READERS:
        raise ConfigError(
            f"identifying a viscosity needs a Sys-ID model (one that reads it), not a "
            f"{model.config.kind!r} one"
        )
    if horizon is not None:
        horizon = check_horizon(horizon) or None
        if horizon is not None and error is not None:
            raise ConfigError("a horizon needs the one-to-one error; leave error at its default")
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
        if horizon is not None:
            errs_all = _shooting_errors(model, items, n_given, horizon, progress)
        else:
            steps = int(items[0]["pos"].shape[0]) - n_given
            preds = batched_rollout(model, items, n_given, steps, sample=False, progress=progress)
        best = []
        k = 0
        for i, (s, cs) in enumerate(zip(seqs, cands, strict=True)):
            if horizon is not None:
                errs = errs_all[k : k + len(cs)]
            elif error is None:
                errs = np.array(
                    [per_frame_one_to_one(preds[k + j][n_given:], s["pos"][n_given:]).mean()
                     for j in range(len(cs))]
                )  # fmt: skip
            else:
                errs = np.array([float(error(preds[k + j], i)) for j in range(len(cs))])
            k += len(cs)
            best.append(_best_point(cs, errs, parabola=round_ == 1))
    return [math.exp(x) for x in best]


def shooting_pieces(frames: int, n_given: int, horizon: int) -> list[tuple[int, int]]:
    """Multiple shooting's pieces of a scene of ``frames`` frames: ``(first, given)``,
    the piece's first frame and how many frames from there it is given. The first piece
    is the scene's own ``n_given``; each later one starts ``horizon`` frames on, given
    the truth's two frames there (a velocity by the integrator's definition)."""
    pieces = [(0, n_given)]
    t0 = n_given - 1 + horizon  # the last given frame of the next piece
    while t0 < frames - 1:
        pieces.append((t0 - 1, 2))
        t0 += horizon
    return pieces


def _shooting_errors(model, items, n_given: int, horizon: int, progress=None) -> np.ndarray:
    """``identify_viscosity``'s error of each item under multiple shooting: the
    one-to-one distance over every frame after the given ones, each frame predicted by
    the piece it falls in, at most ``horizon`` steps from the truth."""
    frames = int(items[0]["pos"].shape[0])
    if frames <= n_given:
        raise ConfigError(f"scenes of {frames} frames leave none after the {n_given} given")
    if any(int(it["pos"].shape[0]) != frames for it in items):
        raise ConfigError("multiple shooting needs scenes of one length; cut them to the shortest")
    pieces = shooting_pieces(frames, n_given, horizon)
    sums = np.zeros(len(items))
    for given in sorted({g for _, g in pieces}):
        starts = [a for a, g in pieces if g == given]
        chunk = []
        for it in items:
            for a in starts:
                chunk.append(dict(it, pos=it["pos"][a : a + given], vel=it["vel"][a : a + given]))
        preds = batched_rollout(model, chunk, given, horizon, sample=False)
        k = 0
        for i, it in enumerate(items):
            for a in starts:
                end = min(a + given + horizon, frames)  # this piece's frames end here
                pred = preds[k][given : end - a]
                sums[i] += per_frame_one_to_one(pred, it["pos"][a + given : end]).sum()
                k += 1
    if progress is not None:
        progress.update(len(items))
    return sums / (frames - n_given)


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
