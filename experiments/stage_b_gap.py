"""How much of the gap to the oracle does Stage B close? For each fluid folder learned
from a video by ``learn --method ours``, the observation loss (the folder's own, on the
same first frame and observed frames) of three rollouts: Stage B's start (the posterior
means at 0, ``<loss>_before``), its end (``<loss>_after``), both from ``fluid.json``,
and a Sys-ID model given the true viscosity (the oracle), computed here. Issue 25 asks
that Stage B close at least half of ``before - oracle``.

    .venv/bin/python experiments/stage_b_gap.py runs/s15/ours/log_0.01 ... \\
        --oracle small-sysid-relax2 --out runs/s15/gap.json

The true viscosity is read from the video's name (``..._nu0.08``) unless ``--nu`` gives
one per fluid.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import replace
from pathlib import Path

import torch

from liphys.data.files import write_json_atomic
from liphys.stages import load_simulator
from liphys.stages.baselines import SysIDFit
from liphys.stages.learn import _video
from liphys.stages.renderer import read_particles
from liphys.stages.stage_b import StageBConfig


def oracle_loss(fluid: Path, oracle, nu: float) -> tuple[float, str]:
    """The folder's observation loss of ``oracle``'s rollout at ``nu`` from its first frame."""
    info = json.loads((fluid / "fluid.json").read_text())
    req = info["request"]
    src = Path(req["reuse"]) if req.get("reuse") else fluid
    x0 = read_particles(src / "initial" / "initial.h5")[0]
    video = _video(Path(req["video"]), req.get("container"), oracle)
    a, b = info["observed_frames"]
    cfg = StageBConfig(iterations=1, loss=req["stage_b"]["loss"])
    fit = SysIDFit(oracle, None, video, x0, cfg, list(range(a, b + 1)))
    n = len(fit.x0)
    rho = math.sqrt(oracle.config.density_range[0] * oracle.config.density_range[1])
    batch = replace(fit.batch, viscosity=torch.full((n,), nu), density=torch.full((n,), rho))
    with torch.no_grad():
        return float(fit.photometric(fit.rollout_states(batch), fit.fixed_rays())), fit.loss_name


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fluids", type=Path, nargs="+", help="fluid folders (learn --method ours)")
    ap.add_argument("--oracle", default="small-sysid-relax2", help="Sys-ID model")
    ap.add_argument("--nu", type=float, nargs="*", help="true viscosity per fluid")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    oracle = load_simulator(args.oracle)[0].eval()
    rows = []
    for i, fluid in enumerate(args.fluids):
        info = json.loads((fluid / "fluid.json").read_text())
        if args.nu:
            nu = args.nu[i]
        else:
            nu = float(re.search(r"_nu([0-9.]+)", info["request"]["video"]).group(1))
        at_truth, name = oracle_loss(fluid, oracle, nu)
        b = info["stage_b"]
        before, after = b[f"{name}_before"], b[f"{name}_after"]
        gap = before - at_truth
        row = {"fluid": str(fluid), "true_nu": nu, "before": before, "after": after,
               "oracle": at_truth, "closed": (before - after) / gap if gap > 0 else None,
               "searched_nu": b.get("latent_search", {}).get("viscosity")}  # fmt: skip
        rows.append(row)
        closed = "n/a (the start is already below the oracle)" if gap <= 0 else (
            f"{100 * row['closed']:.0f} %")  # fmt: skip
        print(f"{fluid}: nu {nu:g}: before {before:.5f}, after {after:.5f}, oracle "
              f"{at_truth:.5f}; closed {closed}", flush=True)  # fmt: skip
    write_json_atomic(args.out, {"oracle": args.oracle, "rows": rows})


if __name__ == "__main__":
    main()
