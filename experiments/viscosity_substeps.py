"""Issue 24: a Sys-ID model's viscosity step sub-stepped without retraining. K backward-Euler
steps of dt / K in place of the one step it was trained with; does the response ratio move?

    .venv/bin/python experiments/viscosity_substeps.py small-sysid 1 4 16 --out runs/substeps.json

One backward-Euler step of dt damps a velocity mode of rate λ by 1 / (1 + λ dt); the
solver's small explicit steps damp it by about exp(-λ dt). For a thick fluid's bulk modes
(λ dt of a few at ν 0.4) one step damps several times too little, and the network has to
make up the rest (``SimulatorConfig.viscosity_substeps``). This sets the model's K for the
evaluation only, on the response set (``liphys generate response``), without identification.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from liphys.eval.response import evaluate_response, summarise
from liphys.stages import load_simulator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="a Sys-ID model with --transition sph_viscosity")
    ap.add_argument("substeps", type=int, nargs="+", help="values of K to try")
    ap.add_argument("--data", type=Path, default=Path("data/small/response"))
    ap.add_argument("--out", type=Path, default=None, help="JSON of the summaries")
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = {}
    for k in args.substeps:
        model = load_simulator(args.model)[0].with_config(viscosity_substeps=k)
        name = f"{args.model} K={k}"
        rep = evaluate_response([(name, model.eval())], args.data, progress=False)
        s = out[k] = summarise(rep)["models"][name]
        print(
            f"K={k}: {s['error_mm']:.1f} mm at the true nu "
            f"({', '.join(f'{x:.1f}' for x in s['error_per_level_mm'])} per nu), "
            f"/ neighbouring spread {s['error_over_neighbour']['mean']:.3f}, response ratio "
            f"{s['response_ratio']['mean']:.4f} ({s['response_ratio']['min']:.4f}-"
            f"{s['response_ratio']['max']:.4f})",
            flush=True,
        )
    if args.out is not None:
        args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
