"""Which viscosity does a model need to act as a fluid of true viscosity ν? On the response
set, each of the first ``--starts`` starts at each true ν given is rolled out (frames 2-60,
two given) with the viscosity the transition applies pinned at every value of a ladder,
and the one-to-one error to the truth is tabulated. A latent model is pinned through
``pinned_viscosity`` (latent dimension 0); a Sys-ID model is given the ν as its input. The
transition's ceiling is lifted to the ladder's top (``SimulatorConfig.viscosity_max``), so
the ladder may reach past the training range. Where the best pinned ν sits above the truth,
the model acts thinner than the ν it applies: a latent search or Stage B then needs room
above the range to match the thickest fluids (``learn --b-viscosity-headroom``).

    .venv/bin/python experiments/latent_calibration.py small-probabilistic-log \\
        --data data/small/response --out runs/s16/calibration_prob.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from liphys.data.files import write_json_atomic
from liphys.eval.response import load_response_set
from liphys.generate.recipes import response_split
from liphys.models.simulator import batched_rollout
from liphys.stages import load_simulator
from liphys.stages.identify import per_frame_one_to_one, rollout_item

LADDER = (0.1, 0.2, 0.3, 0.4, 0.55, 0.7, 0.9, 1.2)


def errors(model, seqs, ladder, n_given=2) -> dict[float, float]:
    """Mean one-to-one error (mm) of ``seqs`` against the model pinned at each ν."""
    items = [rollout_item(s) for s in seqs]
    steps = int(seqs[0]["pos"].shape[0]) - n_given
    out = {}
    for nu in ladder:
        if getattr(model, "reads_viscosity", False):
            with model.pinned_viscosity(nu):
                preds = batched_rollout(model, items, n_given, steps, False)
        else:
            given = [{**it, "viscosity": torch.full_like(it["viscosity"], nu)} for it in items]
            preds = batched_rollout(model, given, n_given, steps, False)
        e = [per_frame_one_to_one(p[n_given:], s["pos"][n_given:]).mean()
             for p, s in zip(preds, seqs, strict=True)]  # fmt: skip
        out[nu] = 1000 * float(np.mean(e))
        print(f"  pinned {nu:g}: {out[nu]:.1f} mm", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="a shipped model's name, a run folder or a checkpoint")
    ap.add_argument("--data", type=Path, default=Path("data/small/response"))
    ap.add_argument("--truth", type=float, nargs="+", default=[0.1, 0.2, 0.4])
    ap.add_argument("--ladder", type=float, nargs="+", default=list(LADDER))
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_simulator(args.model)
    if model.config.transition != "sph_viscosity":
        raise SystemExit(f"{args.model}: its transition applies no viscosity it reads")
    model.with_viscosity_max(max(max(args.ladder), model.config.viscosity_range[1]))
    sets = load_response_set(args.data)
    report = {"model": args.model, "data": str(args.data), "starts": args.starts, "rows": []}
    for nu in args.truth:
        print(f"truth nu {nu:g}", flush=True)
        err = errors(model, sets[response_split(nu)][: args.starts], args.ladder)
        best = min(err, key=err.get)
        report["rows"].append({"truth": nu, "error_mm": err, "best": best})
    write_json_atomic(args.out, report)
    for r in report["rows"]:
        e = r["error_mm"][r["best"]]
        print(f"truth {r['truth']:g}: best pinned {r['best']:g} ({e:.1f} mm)")


if __name__ == "__main__":
    main()
