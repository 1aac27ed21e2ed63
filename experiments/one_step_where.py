"""Where Table 2's one-step error d_{t+1} is made: by the frame it is predicted (flight,
splash, settled fluid) and by particle (near a wall or not, slow or moving).

    .venv/bin/python experiments/one_step_where.py small-cconv small-sysid --scenes 6

Every window of 2 given frames and 1 predicted, at every start of each scene (Table 2
steps its windows by ``short_stride``; here every start), on ``--scenes`` test scenes
spread over the 60 of ``data/small/particles``. Prints, per model, the mean d_{t+1} (mm)
over the frames 0-20, 20-60 and 60 on, and the shares of the summed error made by
particles within 3 radii of the container's box and by particles slower than 0.1 m/s.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from liphys.data.dataset import ParticleSequences
from liphys.data.files import split_path
from liphys.eval.particles import _scene_item
from liphys.models.simulator import batched_rollout
from liphys.stages import load_simulator

BINS = ((0, 20), (20, 60), (60, 10**9))


def where(model, seqs, n_scenes: int) -> dict:
    per_bin = {b: [] for b in BINS}
    near_wall = total = slow = 0.0
    for si in range(n_scenes):
        seq = seqs[si * (len(seqs) // n_scenes)]
        T = int(seq["pos"].shape[0])
        starts = list(range(T - 3))
        with torch.no_grad():
            preds = batched_rollout(model, [_scene_item(seq, a, 3) for a in starts], 2, 1, False)
        r = float(seq["particle_radius"])
        lo, hi = seq["box"].min(0).values, seq["box"].max(0).values
        for a, p in zip(starts, preds, strict=True):
            t = seq["pos"][a + 2]
            e = torch.linalg.vector_norm(p[2].double() - t.double(), dim=-1).numpy()
            per_bin[next(b for b in BINS if b[0] <= a + 2 < b[1])].append(e.mean())
            near = (((t - lo).min(1).values < 3 * r) | ((hi - t).min(1).values < 3 * r)).numpy()
            speed = torch.linalg.vector_norm(seq["pos"][a + 1] - seq["pos"][a], dim=-1)
            speed = speed.numpy() / float(seq["dt"])
            near_wall += e[near].sum()
            slow += e[speed < 0.1].sum()
            total += e.sum()
    out = {f"frames {lo}-{hi if hi < 10**9 else ''}": 1000 * float(np.mean(v))
           for (lo, hi), v in per_bin.items()}  # fmt: skip
    out["share near a wall"] = near_wall / total
    out["share slower than 0.1 m/s"] = slow / total
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--data", default="data/small/particles")
    ap.add_argument("--scenes", type=int, default=6)
    args = ap.parse_args()
    torch.set_num_threads(1)
    seqs = ParticleSequences(split_path(args.data, "test"))
    for name in args.models:
        model, _ = load_simulator(name)
        print(name, json.dumps(where(model.eval(), seqs, args.scenes)), flush=True)


if __name__ == "__main__":
    main()
