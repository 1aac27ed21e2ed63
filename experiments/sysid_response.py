"""Does knowing the properties pay over a long rollout? A Sys-ID model's Table 2 when
every particle is given its true viscosity and density, against the same model given one
fixed (viscosity, density) for every particle of every scene.

    .venv/bin/python experiments/sysid_response.py small-sysid-paper --data data/small/particles

If the fixed rows that span the training range are far worse than the true one, the
model reads the properties strongly; if the row at the dataset's mean viscosity is
close to the true one, knowing each scene's viscosity buys little over guessing the
mean, and no latent can win more than that gap through this transition.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from liphys.eval import EvalSettings
from liphys.eval.particles import evaluate_particles
from liphys.models import build_simulator
from liphys.presets import get_simulator_preset
from liphys.stages import load_simulator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a Sys-ID model (shipped name or run folder)")
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--viscosity", type=float, nargs="+", default=[0.01, 0.1, 0.205, 0.3, 0.4])
    ap.add_argument("--density", type=float, default=1250.0, help="kg/m^3, with every fixed ν")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    model, meta = load_simulator(args.run)
    if model.config.kind != "sysid":
        raise SystemExit(f"{args.run} is a {model.config.kind} model; give a Sys-ID model")
    methods = [("true ν, ρ", str(args.run), model, True)]
    for nu in args.viscosity:
        cfg = dataclasses.replace(model.config, fixed_properties=(nu, args.density))
        fixed = build_simulator(cfg)
        fixed.load_state_dict(model.state_dict())
        methods.append(
            (f"every particle ν {nu:g}, ρ {args.density:g}", str(args.run), fixed.eval(), True)
        )
    preset = meta.get("train_config", {}).get("preset", "small")
    settings = EvalSettings.for_preset(get_simulator_preset(preset))
    settings.scenes, settings.samples = args.scenes, 1
    rows, md = evaluate_particles(methods, args.data, settings, None, 0, False, args.workers)
    print(md)
    if args.out:
        args.out.write_text(
            json.dumps({"run": str(args.run), "data": str(args.data), "rows": rows}, indent=1)
        )


if __name__ == "__main__":
    main()
