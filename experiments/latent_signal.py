"""What a latent could learn about viscosity from Stage A's training windows, and how
clearly the loss says so. Three measurements on the ``small`` dataset:

1. **sensitivity**: a Sys-ID model's position loss over a training window when every
   particle's viscosity input is one constant from -1 to 1 (unit scale): how much the
   constant changes the loss, and how well the best constant tracks the scene's true
   viscosity (correlation). A posterior that put the viscosity where this model reads it
   would be rewarded by this much.
2. **features**: how well the scene mean of a latent model's posterior GRU state after
   the window's frames predicts the true viscosity (ridge regression, held-out R^2). The
   posterior's mean is a linear head on that state, so this bounds what it can give
   before its encoder and GRU learn anything.
3. **gradient**: the position loss's gradient on the posterior head's dimension-0 mean
   weights over several batches (the row a Sys-ID warm start makes the viscosity): the
   mean cosine between batches and |mean| / mean |g| (1: every batch agrees; 0: noise).

``--starts A B`` draws the windows of 1 and 2 from those whose first frame is in [A, B)
(3 draws from every window, as training does). Usage::

    python experiments/latent_signal.py --model small-probabilistic-paper --sysid small-sysid-paper
"""

from __future__ import annotations

import argparse
import json
import tempfile

import numpy as np
import torch

from liphys.data import ParticleWindows
from liphys.models import SceneBatch, build_simulator
from liphys.models.simulator import to_unit
from liphys.stages import load_simulator, make_config
from liphys.stages.stage_a import StageATrainer


def _windows(data, k, m, starts, n, seed):
    ds = ParticleWindows([f"{data}/train.h5"], k=k, m=m)
    keep = [i for i, (_, _, s) in enumerate(ds.items) if starts[0] <= s < starts[1]]
    g = torch.Generator().manual_seed(seed)
    return ds, [keep[j] for j in torch.randint(len(keep), (n,), generator=g).tolist()]


def sensitivity(sysid, data, starts, n=24, seed=0) -> dict:
    ds, idx = _windows(data, 2, 5, starts, n, seed)
    cs = np.linspace(-1, 1, 9)
    best, true, spread = [], [], []
    for i in idx:
        s = ds[i]
        b = SceneBatch.from_samples([s], sysid.config.radius)
        losses = []
        for c in cs:
            u = sysid.physical_inputs(b).clone()
            u[:, 0] = float(c)
            p, v, err = s["pos_in"][-1].float(), s["vel_in"][-1].float(), 0.0
            with torch.no_grad():
                for t in range(s["pos_out"].shape[0]):
                    p, v, nb = sysid.transition(p, v, u, b, sysid.gravity)
                    err += float(sysid.position_error(p, s["pos_out"][t].float(), nb))
            losses.append(err)
        losses = np.asarray(losses)
        best.append(cs[losses.argmin()])
        nu = torch.tensor(float(s["viscosity"].float().mean()))
        true.append(float(to_unit(nu, sysid.config.viscosity_range)))
        spread.append((losses.max() - losses.min()) / losses.min())
    return {
        "windows": n,
        "best_constant_vs_true_corr": float(np.corrcoef(true, best)[0, 1]),
        "loss_range_over_min": float(np.mean(spread)),
    }


def features(model, data, starts, k=7, n=160, seed=0, lam=0.1) -> dict:
    ds, idx = _windows(data, k, 1, starts, n, seed)
    cfg = model.config
    hs, ys = [], []
    for i in idx:
        s = ds[i]
        b = SceneBatch.from_samples([s], cfg.radius)
        mem = {"post": (model._zeros(b, cfg.gru_hidden), model._zeros(b, cfg.latent_dim))}
        with torch.no_grad():
            for t in range(k):
                pos, vel = s["pos_in"][t].float(), s["vel_in"][t].float()
                model._chain_step(model.posterior, mem, "post", pos, vel, b)
        hs.append(mem["post"][0].mean(0).numpy())  # the GRU state after the last frame
        ys.append(float(s["viscosity"].float().mean()))
    h, y = np.asarray(hs), np.asarray(ys)
    a = int(0.7 * n)
    x = np.c_[h, np.ones(n)]
    w = np.linalg.solve(x[:a].T @ x[:a] + lam * np.eye(x.shape[1]), x[:a].T @ y[:a])
    pred = x[a:] @ w
    r2 = 1 - ((y[a:] - pred) ** 2).sum() / ((y[a:] - y[a:].mean()) ** 2).sum()
    return {"frames": k, "windows": n, "held_out_r2": float(r2)}


def gradient(data, init, batches=10, kind="probabilistic", checkpoint=None) -> dict:
    cfg = make_config(
        data, kind, "small", window=(2, 5), beta=0.01, kl_floor=0.3, init=init, latent_std=0.1
    )
    tr = StageATrainer(tempfile.mkdtemp(), cfg)
    if checkpoint:
        tr.model.load_state_dict(torch.load(checkpoint, weights_only=False)["model"])
    m = tr.model
    for p in m.transition.parameters():
        p.requires_grad_(False)
    gs = []
    for i in range(batches):
        terms = m.loss(tr.draw(), torch.Generator().manual_seed(i))
        m.zero_grad(set_to_none=True)
        terms["position"].backward()
        gs.append(m.posterior.head.weight.grad[0].clone())
    g = torch.stack(gs)
    u = g / g.norm(dim=1, keepdim=True)
    cos = (u @ u.T).sum() - batches
    return {
        "batches": batches,
        "mean_cosine": float(cos / (batches * (batches - 1))),
        "mean_over_norm": float(g.mean(0).norm() / g.norm(dim=1).mean()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/small/particles")
    ap.add_argument(
        "--model", default="small-probabilistic-paper", help="latent model (architecture)"
    )
    ap.add_argument("--sysid", default="small-sysid-paper")
    ap.add_argument("--starts", type=int, nargs=2, default=(0, 194), metavar=("A", "B"))
    ap.add_argument("--untrained", action="store_true", help="features of fresh weights")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    sysid = load_simulator(args.sysid)[0].eval()
    model = load_simulator(args.model)[0]
    if args.untrained:
        torch.manual_seed(0)
        model = build_simulator(model.config)
    model.eval()
    res = {
        "starts": list(args.starts),
        "sensitivity": sensitivity(sysid, args.data, args.starts),
        "features_7": features(model, args.data, args.starts, k=7),
        "features_20": features(model, args.data, args.starts, k=20),
        "gradient": gradient(args.data, args.sysid),
    }
    print(json.dumps(res, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
