"""A ceiling, not a method: can the posterior chain learn to read the viscosity from a
window's frames at all when it is *given the labels*?

The encoder and posterior GRU of a fresh latent model are trained by least squares to put
each window's unit-scaled viscosity (Sys-ID's scaling) into latent dimension 0, from its
``--frames`` frames; every 100 iterations the scene-mean of dimension 0 is scored on 60
fixed test windows (R^2 and correlation). If this does not learn within a budget, no
label-free training of the same chain can be expected to within it. Usage::

    python experiments/latent_supervised.py --frames 7 --iterations 400
    python experiments/latent_supervised.py --frames 20 --max-start 10 --iterations 300
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from liphys.data import ParticleWindows
from liphys.models import SceneBatch, build_simulator
from liphys.models.simulator import to_unit
from liphys.stages import load_simulator


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/small/particles")
    ap.add_argument("--model", default="small-probabilistic-paper", help="architecture to copy")
    ap.add_argument("--frames", type=int, default=7)
    ap.add_argument("--max-start", type=int, default=0, help="windows start before this frame")
    ap.add_argument("--iterations", type=int, default=400)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    config = load_simulator(args.model)[0].config
    torch.manual_seed(args.seed)
    m = build_simulator(config)
    cfg, k = m.config, args.frames
    train = ParticleWindows([f"{args.data}/train.h5"], k=k, m=1, max_start=args.max_start)
    test = ParticleWindows([f"{args.data}/test.h5"], k=k, m=1, max_start=args.max_start)
    opt = torch.optim.Adam([*m.encoder.parameters(), *m.posterior.parameters()], lr=args.lr)
    draws = torch.Generator().manual_seed(args.seed)
    fixed = torch.randint(len(test), (60,), generator=torch.Generator().manual_seed(5)).tolist()

    def dim0(s):
        b = SceneBatch.from_samples([s], cfg.radius)
        mem = {"post": (m._zeros(b, cfg.gru_hidden), m._zeros(b, cfg.latent_dim))}
        for t in range(k):
            mu, _ = m._chain_step(m.posterior, mem, "post", s["pos_in"][t].float(),
                                  s["vel_in"][t].float(), b)  # fmt: skip
        return mu[:, 0]

    def unit_nu(s):
        return float(to_unit(s["viscosity"].float().mean(), cfg.viscosity_range))

    t0 = time.time()
    for it in range(args.iterations + 1):
        if it % 100 == 0:
            with torch.no_grad():
                pred = np.array([float(dim0(test[i]).mean()) for i in fixed])
            true = np.array([unit_nu(test[i]) for i in fixed])
            r2 = 1 - ((true - pred) ** 2).sum() / ((true - true.mean()) ** 2).sum()
            corr = np.corrcoef(pred, true)[0, 1]
            print(f"iteration {it}: test R^2 {r2:.3f}, corr {corr:.3f} ({time.time() - t0:.0f} s)")
        if it == args.iterations:
            break
        loss = sum(
            ((dim0(train[i]) - unit_nu(train[i])) ** 2).mean()
            for i in torch.randint(len(train), (args.batch,), generator=draws).tolist()
        )
        opt.zero_grad()
        loss.backward()
        opt.step()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
