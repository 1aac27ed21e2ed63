"""Issue 24's SPH viscosity step, as the library runs it against the way it ran before
2026-12-21, side by side in one process: a rollout of ``small-sysid-curriculum`` (ms a
frame) and one training iteration (forward and backward, s), each in ``--rounds``
alternating rounds on the `small` Dam Break simulated here by SPlisHSPlasH, with the
model told each of ``--viscosities`` (the solve takes more iterations the thicker the
fluid: about 4 at ν 0.01, 10 at 0.1, 21 at 0.4).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_viscosity.py [--model NAME]

The baseline multiplies by L gathering both ends of every pair (``laplacian``) and
back-propagates through every conjugate-gradient iteration; the library multiplies by
sparse matrices (``BlockOperator``) and differentiates the solve implicitly
(``_BackwardEuler``). Also printed: how far apart the two rollouts and gradients are.
"""

from __future__ import annotations

import argparse
import statistics
import time
from contextlib import contextmanager

import torch

from bench_simulator import _window, dam_break_item  # noqa: E402 - run from benchmarks/
from liphys.models import sph_viscosity as sv
from liphys.store.loading import load_simulator


def _baseline_step(positions, velocities, viscosity, particle_radius, dt, ij=None,
                   iterations=24, tol=1e-6):  # fmt: skip
    """The step as it was: gathered products, autograd through every iteration."""
    ij = sv.pairs(positions, particle_radius) if ij is None else ij
    if ij[0].numel() == 0:
        return velocities
    x, c = sv.coefficients(positions, viscosity, particle_radius, ij)
    return sv.conjugate_gradients(
        lambda u: u + dt * sv.laplacian(u, x, c, ij), velocities, iterations, tol
    )


@contextmanager
def _step(fn):
    saved = sv.implicit_step
    sv.implicit_step = fn
    try:
        yield
    finally:
        sv.implicit_step = saved


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="small-sysid-curriculum")
    ap.add_argument("--frames", type=int, default=60, help="solver frames of the Dam Break")
    ap.add_argument("--steps", type=int, default=30, help="rollout frames timed")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--viscosities", type=float, nargs="+", default=[0.02, 0.08, 0.4])
    ap.add_argument("--cache", default=None)
    args = ap.parse_args()
    item = dam_break_item("small", args.frames, args.cache)
    model, _ = load_simulator(args.model)
    if model.config.transition != "sph_viscosity":
        raise SystemExit(f"{args.model} has no SPH viscosity step to time")
    ways = {
        "before (gathered, unrolled)": _baseline_step,
        "now (sparse, implicit)": sv.implicit_step,
    }
    for nu in args.viscosities:
        told = {**item, "viscosity": torch.full_like(item["viscosity"], nu)}
        _compare(model, told, ways, args, f"ν {nu:g}")


def _compare(model, item, ways, args, label: str) -> None:
    """Time and print both ways on ``item``."""
    n = item["pos"].shape[1]
    wins = [_window(item, s) for s in (10, 20, 30, 40)]
    times = {k: {"rollout": [], "train": []} for k in ways}
    out = {}
    for _ in range(args.rounds):
        for name, fn in ways.items():
            with _step(fn):
                model.rollout([item], 2, 2, sample=False)  # warm-up
                t0 = time.perf_counter()
                traj = model.rollout([item], 2, args.steps, sample=False)[0]
                times[name]["rollout"].append(1000 * (time.perf_counter() - t0) / args.steps)
                model.zero_grad()
                t0 = time.perf_counter()
                model.loss(wins)["total"].backward()
                times[name]["train"].append(time.perf_counter() - t0)
                grad = torch.cat(
                    [p.grad.flatten() for p in model.parameters() if p.grad is not None]
                )
                out[name] = (traj, grad)
    threads = torch.get_num_threads()
    print(f"\n{args.model} on the small Dam Break ({n:,} particles) told {label}, {threads} thread")
    print("\n| | rollout ms a frame (median; rounds) | training iteration s (median; rounds) |")
    print("|---|---:|---:|")
    for name, t in times.items():
        r, tr = t["rollout"], t["train"]
        each_r, each_t = ", ".join(f"{x:.1f}" for x in r), ", ".join(f"{x:.2f}" for x in tr)
        med_r, med_t = statistics.median(r), statistics.median(tr)
        print(f"| {name} | {med_r:.1f} ({each_r}) | {med_t:.2f} ({each_t}) |")
    (a, ga), (b, gb) = out.values()
    before, now = ({k: statistics.median(v) for k, v in t.items()} for t in times.values())
    print(f"\nspeed-up: rollout {before['rollout'] / now['rollout']:.2f}x, training "
          f"{before['train'] / now['train']:.2f}x (4 windows of 2 predicted frames)")  # fmt: skip
    diff = 1000 * float((a - b).abs().max())
    rel = float((ga - gb).norm() / ga.norm())
    print(f"rollouts' largest difference {diff:.3f} mm over {args.steps} frames; gradients' "
          f"relative difference {rel:.1e}")  # fmt: skip


if __name__ == "__main__":
    main()
