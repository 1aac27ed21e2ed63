"""Does Stage C carry what Stage B read? A fluid learned from particles (``liphys learn
PARTICLES``) has Stage B's posterior on the observed scene; in a new scene it runs on its
adapted prior (Stage C). This reruns Stage C alone on that fluid's Stage B result with
other settings, then reads what the adapted prior applies as ν in the next start of the
response set (the mean of ν(z₀) over particles and frames, the prior's means) and its
one-to-one error there, beside the same rollout with dimension 0 pinned to Stage B's
reading (what a prior that carried the reading would do), and the fluid's row of the
transfer table (its one-to-one error in that start at every ν).

    .venv/bin/python experiments/stage_c_adapt.py FLUID --data data/small/response \
        --set lr=0.01 --set iterations=240,beta=1

FLUID is a fluid of ``evaluate response --learn`` (``<start>_nu<ν>``); its request gives
the particles, scene, frames and simulator. Each ``--set`` is one variant of Stage C's
fields (``lr``, ``iterations``, ``beta``, comma-separated), the preset's first.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

from liphys.eval.response import load_response_set
from liphys.generate.recipes import RESPONSE_VISCOSITIES, response_split
from liphys.models.simulator import batched_rollout
from liphys.stages import load_simulator
from liphys.stages.identify import per_frame_one_to_one, rollout_item
from liphys.stages.learn import headroom, learn_preset
from liphys.stages.stage_b import ParticleObservation, load_posterior
from liphys.stages.stage_c import StageC


def _applied(model, item) -> tuple[float, torch.Tensor]:
    """The mean ν the model's latents apply over a rollout of ``item`` on the prior's
    means, and the rollout."""
    seen, forward = [], model.transition.forward
    model.transition.forward = lambda *a, **k: seen.append(a[2].detach()) or forward(*a, **k)
    try:
        with torch.no_grad():
            T = int(item["pos"].shape[0])
            pred = batched_rollout(model, [item], 2, T - 2, False)[0]
    finally:
        model.transition.forward = forward
    return float(torch.stack([model.transition.viscosity(z).mean() for z in seen]).mean()), pred


def _error_mm(pred, seq) -> float:
    return 1000 * float(per_frame_one_to_one(pred[2:], seq["pos"][2:]).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fluid", type=Path)
    ap.add_argument("--data", type=Path, required=True, help="the response set")
    ap.add_argument("--set", action="append", default=[], help="Stage C fields, k=v,...")
    ap.add_argument("--skip-preset", action="store_true", help="only the --set variants")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    req = json.loads((args.fluid / "request.json").read_text())
    lp = learn_preset(req["preset"])
    b_cfg = replace(lp.stage_b, **req["stage_b"])
    base = replace(lp.stage_c, **req["stage_c"])
    obs = ParticleObservation(req["particles"], req["scene"], req["frames"], at_most=lp.frames)
    frames_obs = list(range(1, obs.n_frames))
    target = load_posterior(args.fluid / "stage_b")
    sets = load_response_set(args.data)
    split = Path(req["particles"]).stem
    names = [s["scene"] for s in sets[split]]
    b = (names.index(req["scene"]) + 1) % len(names)
    seq = sets[split][b]
    item = rollout_item(seq)
    splits = [response_split(nu) for nu in RESPONSE_VISCOSITIES]  # the transfer row's columns
    others = [rollout_item(sets[sp][b]) for sp in splits]
    sim, _ = load_simulator(req["simulator"])
    sim = headroom(sim, b_cfg)
    read = float(sim.transition.viscosity(torch.as_tensor(target[0])).mean())
    with sim.pinned_viscosity(read):
        _, pinned = _applied(sim, item)
    print(f"{args.fluid.name}: Stage B reads ν {read:.3f}; pinned to it in {names[b]}: "
          f"{_error_mm(pinned, seq):.1f} mm", flush=True)  # fmt: skip
    rows = []
    for spec in ([] if args.skip_preset else [""]) + args.set:
        fields = {}
        for kv in filter(None, spec.split(",")):
            k, v = kv.split("=")
            fields[k] = int(v) if k == "iterations" else float(v)
        cfg = replace(base, **fields)
        model = headroom(load_simulator(req["simulator"])[0], b_cfg)
        with tempfile.TemporaryDirectory() as tmp:
            fit = StageC(model, None, obs, None, target, cfg, frames_obs, run=Path(tmp) / "c")
            metrics = fit.fit(False)
        model.eval()
        nu, pred = _applied(model, item)
        with torch.no_grad():
            preds = batched_rollout(model, others, 2, int(seq["pos"].shape[0]) - 2, False)
        row = {"stage_c": fields or "the preset's", "kl_after": metrics.get("kl_after"),
               "applied_nu": nu, "error_mm": _error_mm(pred, seq),
               "transfer_row_mm": [_error_mm(p, q) for p, q in zip(preds, others, strict=True)],
               "transfer_columns": splits}  # fmt: skip
        rows.append(row)
        print(f"  Stage C {fields or 'as the preset'}: KL {row['kl_after']:.1f}, the adapted "
              f"prior applies ν {nu:.3f}, {row['error_mm']:.1f} mm", flush=True)  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps({"fluid": str(args.fluid), "stage_b_read": read,
                                        "pinned_mm": _error_mm(pinned, seq), "rows": rows},
                                       indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
