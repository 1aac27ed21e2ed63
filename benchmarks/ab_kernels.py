"""The fused kernels of a git revision against the working tree's, on whole rollouts of
the Dam Break (paper size by default), interleaved in one process (this machine's speed
drifts over minutes, so two separate runs do not compare):

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/ab_kernels.py [--rev HEAD] [--steps 5]
        [--preset small] [--issue24] [--shipped small-sysid-relax3 ...]

Both kernel files are built (the revision's as its own extension), the same untrained
models at the preset's widths roll out the same scene with each in turn, ``--alternations`` times;
each time is the marginal cost of a frame (``steps`` frames minus reading the 2 given
ones), and the table gives the fastest of each, their ratio and how far the two
trajectories end apart.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.cpp_extension import load

from bench_simulator import ISSUE24_RECIPE, _window, dam_break_item, untrained  # noqa: E402
from liphys.ops import _fused
from liphys.presets import get_preset, get_simulator_preset
from liphys.store.loading import load_simulator


def _train_iteration(model, item: dict, predicted: int) -> tuple[float, torch.Tensor]:
    """Seconds of one forward and backward pass on 4 windows of the scene (2 given frames,
    ``predicted`` compared), and the gradient (a vector), which should not depend on the
    kernels beyond float rounding."""
    wins = [_window(item, 2 + 3 * i, predicted) for i in range(4)]
    model.train()
    model.zero_grad()
    torch.manual_seed(0)  # a latent model draws its latents: the same draws each time
    t0 = time.perf_counter()
    model.loss(wins)["total"].backward()
    took = time.perf_counter() - t0
    grad = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
    return took, grad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="HEAD", help="git revision of the baseline kernels")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--alternations", type=int, default=4)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--preset", default="paper", choices=["small", "paper"])
    ap.add_argument(
        "--issue24", action="store_true",
        help="the models with issue 24's transition (SPH viscosity, conserved momentum, "
        "relative velocities), as its shipped models run",
    )  # fmt: skip
    ap.add_argument(
        "--shipped", nargs="+", default=None, metavar="NAME",
        help="time these shipped or trained models (at --preset's scene) instead of the "
        "untrained cconv and probabilistic ones",
    )  # fmt: skip
    ap.add_argument(
        "--train", action="store_true",
        help="time a training iteration (forward and backward on 4 windows of 2 given and "
        "--steps predicted frames) instead of a rollout",
    )  # fmt: skip
    args = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    src = subprocess.run(
        ["git", "show", f"{args.rev}:src/liphys/ops/_kernels.cpp"],
        cwd=root,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "_kernels_base.cpp"
        path.write_text(src)
        tag = subprocess.run(
            ["git", "rev-parse", "--short", args.rev], cwd=root, capture_output=True, text=True
        ).stdout.strip()
        base = load(
            name=f"liphys_kernels_ab_{tag}",
            sources=[str(path)],
            extra_cflags=_fused.CFLAGS,
            extra_ldflags=["-fopenmp"],
        )
    kernels = {args.rev: base, "working tree": _fused.module()}

    preset = get_preset(args.preset, n_frames=args.frames)
    item = dam_break_item(args.preset, args.frames, args.cache)
    sizes = get_simulator_preset(args.preset)
    recipe = ISSUE24_RECIPE if args.issue24 else {}
    original = _fused.module
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print()
    unit = "s/iteration" if args.train else "ms/frame"
    print(f"| model | {args.rev} {unit} | working tree {unit} | ratio | max apart |")
    print("|---|---:|---:|---:|---:|")
    try:
        for kind in args.shipped or ("cconv", "probabilistic"):
            torch.manual_seed(0)
            if args.shipped:
                model = load_simulator(kind)[0].eval()
            else:
                model = untrained(kind, preset, sizes, **recipe)
            times = {k: [] for k in kernels}
            ends = {}
            for _ in range(args.alternations):
                for name, mod in kernels.items():
                    _fused.module = lambda mod=mod: mod
                    if args.train:
                        t, ends[name] = _train_iteration(model, item, args.steps)
                        times[name].append(t)
                        continue
                    gen = torch.Generator().manual_seed(1)
                    t0 = time.perf_counter()
                    traj = model.rollout([item], 2, args.steps, generator=gen)
                    full = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    model.rollout([item], 2, 0)
                    setup = time.perf_counter() - t0
                    times[name].append(1000 * (full - setup) / args.steps)
                    ends[name] = traj[0][-1]
            a, b = (min(v) for v in times.values())
            apart = float((ends[args.rev] - ends["working tree"]).abs().max())
            digits = 3 if args.train else 1
            print(f"| {kind} | {a:.{digits}f} | {b:.{digits}f} | {b / a:.3f} | {apart:.1e} |",
                  flush=True)  # fmt: skip
    finally:
        _fused.module = original


if __name__ == "__main__":
    main()
