"""Learned simulators against the solver they imitate: training iterations per second and
rollout milliseconds per frame, next to SPlisHSPlasH's own stepping time per frame for
the same scene, all measured in this run.

    .venv/bin/python benchmarks/bench_simulator.py [--frames 40] [--skip-paper] [--bf16]

Scenes: the Dam Break of ``bench_generate`` at the ``small`` radius (0.05 m) and the
``paper`` radius (0.025 m, 10k particles). Models use the preset's widths (``small``
for the small scene, ``paper`` for the paper scene) with untrained weights, which cost
the same as trained ones. Training: one iteration (forward, backward, Adam) on
``--batch`` windows of 2 given and 2 predicted frames of the scene. Rollout: no
gradient, after a warm-up; ms per frame is the time of ``--steps`` predicted frames
minus that of reading the 2 given frames alone, over ``--steps`` (the cost of one more
frame of a long rollout), with the rollout's default Verlet lists; each time is the
fastest of ``--repeats`` (noise on a shared machine only adds time). Timing goes in
``--rounds`` rounds of one solver run then every model's rollouts, so each ratio
compares times taken side by side (this machine's speed drifts over minutes); the table
gives medians over rounds and each round's ratio. Ratio = model ms per frame / solver
ms per frame (below 1: the learned simulator is cheaper than the solver).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from bench_generate import dam_break  # noqa: E402 - run from benchmarks/
from liphys.generate.pipeline import scene_record
from liphys.models import SimulatorConfig, build_simulator
from liphys.ops._fused import set_rollout_precision
from liphys.presets import get_preset, get_simulator_preset
from liphys.sph import SolverRunner, SolverSettings


def _item(rec) -> dict:
    return {
        "pos": torch.from_numpy(rec.positions),
        "vel": torch.from_numpy(rec.velocities),
        "box": torch.from_numpy(rec.boundary_positions),
        "box_normals": torch.from_numpy(rec.boundary_normals),
        "viscosity": torch.from_numpy(rec.viscosity),
        "density": torch.from_numpy(rec.density),
        "particle_radius": float(rec.attrs["particle_radius"]),
        "dt": float(rec.attrs["dt"]),
        "scene": rec.name,
    }


def dam_break_item(preset_name: str, frames: int, cache=None) -> dict:
    """The Dam Break at ``preset_name``'s radius, simulated here by SPlisHSPlasH for
    ``frames`` frames, as a model reads a scene."""
    preset = get_preset(preset_name, n_frames=frames)
    settings = SolverSettings(map_cells_per_metre=preset.map_cells_per_metre)
    spec = dam_break(preset.particle_radius, frames)
    runner = SolverRunner(settings, cache_dir=cache)
    runner.prepare([spec])
    return _item(scene_record(runner.run(spec), settings))


def _window(item: dict, start: int, predicted: int = 2) -> dict:
    """A training window of ``item``: 2 given frames from ``start``, then ``predicted``."""
    s = slice(start, start + 2)
    o = slice(start + 2, start + 2 + predicted)
    return {
        **item,
        "pos_in": item["pos"][s],
        "vel_in": item["vel"][s],
        "pos_out": item["pos"][o],
        "vel_out": item["vel"][o],
        "start": start,
    }


ISSUE24_RECIPE = {
    "integrator": "ballistic",
    "transition": "sph_viscosity",
    "conserve_momentum": True,
    "velocity_input": "relative",
}
"""The transition of issue 24's shipped models (``small-sysid-curriculum``,
``small-probabilistic-log``), which Stage B runs when given them."""


def untrained(kind: str, preset, sizes, **recipe):
    """A freshly initialised model of ``kind`` at a preset's radius and widths (untrained
    weights cost what trained ones cost), with ``recipe``'s config fields."""
    cfg = SimulatorConfig(
        kind=kind,
        particle_radius=preset.particle_radius,
        channels=sizes.channels,
        encoder_channels=sizes.encoder_channels,
        gru_hidden=sizes.gru_hidden,
        **recipe,
    )
    return build_simulator(cfg)


def _timed(fn, repeats: int) -> float:
    """The fastest of ``repeats`` calls: on a shared machine noise only ever adds time."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--steps", type=int, default=10, help="rollout frames timed")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--batch", type=int, default=4, help="windows per training iteration")
    ap.add_argument("--paper-batch", type=int, default=1, help="the same at the paper size")
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--rounds", type=int, default=3, help="solver-then-models rounds")
    ap.add_argument("--cache", default=None)
    ap.add_argument(
        "--kinds", nargs="+", default=["constant_velocity", "cconv", "probabilistic"],
        help="models timed (any simulator kind, e.g. add dpinet tie dmcf for Table 2's "
        "network baselines)",
    )  # fmt: skip
    ap.add_argument(
        "--issue24", nargs="*", default=["sysid", "probabilistic"], metavar="KIND",
        help="also time these kinds with issue 24's transition (SPH viscosity, conserved "
        "momentum, relative velocities), as its shipped models run (default: sysid "
        "probabilistic; none: leave them out)",
    )  # fmt: skip
    ap.add_argument(
        "--bf16", action="store_true",
        help="also time each model's rollout with the bfloat16 GEMM "
        "(liphys.ops._fused.set_rollout_precision), in the same rounds",
    )  # fmt: skip
    args = ap.parse_args()
    torch.manual_seed(0)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '-')}"
    )

    rows = []
    for name in ["small"] if args.skip_paper else ["small", "paper"]:
        preset = get_preset(name, n_frames=args.frames)
        sizes = get_simulator_preset(name)
        settings = SolverSettings(map_cells_per_metre=preset.map_cells_per_metre)
        spec = dam_break(preset.particle_radius, args.frames)
        runner = SolverRunner(settings, cache_dir=args.cache)
        runner.prepare([spec])
        res = runner.run(spec)
        item = _item(scene_record(res, settings))
        n = item["pos"].shape[1]
        batch = args.batch if name == "small" else args.paper_batch
        wins = [_window(item, (2 + 3 * i) % (args.frames - 4)) for i in range(batch)]
        models, train = {}, {}
        variants = [(k, k, {}) for k in args.kinds]
        variants += [(f"{k} (issue 24)", k, ISSUE24_RECIPE) for k in args.issue24]
        for label, kind, recipe in variants:
            model = models[label] = untrained(kind, preset, sizes, **recipe)
            train[label] = float("nan")
            if kind != "constant_velocity":
                opt = torch.optim.Adam(model.parameters(), 1e-3)

                def step(model=model, opt=opt, wins=wins):
                    opt.zero_grad()
                    model.loss(wins)["total"].backward()
                    opt.step()

                step()  # warm-up
                train[label] = 1.0 / _timed(step, args.repeats)
            model.rollout([item], 2, 2)  # warm-up
        # Rounds of solver, then each model: this machine's speed drifts over minutes,
        # so each ratio compares times taken side by side, and the table gives the
        # median over rounds.
        timed = [(k, m, "float32") for k, m in models.items()]
        if args.bf16:
            timed += [(f"{k} (bfloat16)", m, "bfloat16") for k, m in models.items()]
            train.update({f"{k} (bfloat16)": float("nan") for k in models})
        solver, per_frame = [], {k: [] for k, _, _ in timed}
        for r in range(args.rounds):
            run = res if r == 0 else runner.run(spec)
            solver.append(1000 * float(run.stats["stepping_s"]) / (args.frames - 1))
            for kind, model, precision in timed:
                set_rollout_precision(precision)
                # Per frame: the time of `steps` more frames, without the setup (reading
                # the given frames), which a long rollout pays once.
                full = _timed(lambda m=model, it=item: m.rollout([it], 2, args.steps), args.repeats)
                setup = _timed(lambda m=model, it=item: m.rollout([it], 2, 0), args.repeats)
                per_frame[kind].append(1000 * (full - setup) / args.steps)
            set_rollout_precision("float32")
            line = ", ".join(f"{k} {v[-1]:.1f}" for k, v in per_frame.items())
            print(f"  {name} round {r + 1}: SPlisHSPlasH {solver[-1]:.1f}, {line} ms/frame")
        for kind in per_frame:
            ratios = [m / s for m, s in zip(per_frame[kind], solver, strict=True)]
            rows.append((name, n, kind, batch, train[kind], per_frame[kind], solver, ratios))

    print()
    print(
        "| scene | particles | model | train batch | train it/s | rollout ms/frame "
        "| SPlisHSPlasH ms/frame | ratio model/solver (median; per round) |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|")
    for name, n, kind, batch, it_s, ms, solver, ratios in rows:
        its = "-" if it_s != it_s else f"{it_s:.2f}"
        each = ", ".join(f"{x:.3f}" for x in ratios)
        print(
            f"| {name}: dam break | {n:,} | {kind} | {batch} | {its} "
            f"| {statistics.median(ms):.1f} | {statistics.median(solver):.1f} "
            f"| {statistics.median(ratios):.3f} ({each}) |"
        )


if __name__ == "__main__":
    main()
