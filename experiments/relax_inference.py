"""Does density relaxation after a trained network's correction pay, without retraining?

Issue 24's lever "a few density-relaxation iterations after the correction" (Neural SPH,
Toshev et al. 2024, applies it to a trained GNS at inference). For each model and each
iteration count, the response set's yardstick (``evaluate_response``, no identification)
and how compressed the rollouts are: the share of fluid particles whose SPH density
(``models.relax.density``, fluid neighbours only) exceeds the data's rest state, in the
truth and in the model, on the ν 0.02 and ν 0.2 rollouts at frames 10, 20, 30, 45, 60.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/relax_inference.py small-sysid-drift \
        --data data/small/response --iterations 0 2 --out runs/relax
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from liphys.eval.response import (
    evaluate_response,
    load_response_set,
    response_markdown,
    response_split,
)
from liphys.models.config import SimulatorConfig
from liphys.models.relax import density
from liphys.models.simulator import batched_rollout
from liphys.models.sph_viscosity import pairs
from liphys.stages.identify import rollout_item
from liphys.store.loading import load_simulator

FRAMES = (10, 20, 30, 45, 60)


def with_relaxation(model, iterations: int):
    """``model`` with ``relax_iterations`` set in every config it holds."""
    for m in model.modules():
        if isinstance(getattr(m, "config", None), SimulatorConfig):
            m.config = replace(m.config, relax_iterations=iterations)
    return model


def compression(model, sets, r: float) -> dict:
    """Share of particles above rest density and the 99th percentile, truth vs model."""
    out = {"truth": [], "model": []}
    for nu in (0.02, 0.2):
        seqs = sets[response_split(nu)]
        items = [rollout_item(s) for s in seqs]
        with torch.no_grad():
            preds = batched_rollout(model, items, 2, len(seqs[0]["pos"]) - 2, False)
        for s, p in zip(seqs, preds, strict=True):
            for key, src in (("truth", s["pos"]), ("model", p)):
                src = torch.as_tensor(np.asarray(src), dtype=torch.float32)
                for f in FRAMES:
                    rho = density(src[f], r, pairs(src[f], r))
                    out[key].append((float((rho > 1.01).float().mean()), float(rho.max())))
    return {
        k: {"share_above_1.01": float(np.mean([a for a, _ in v])),
            "max_mean": float(np.mean([b for _, b in v])),
            "max": float(np.max([b for _, b in v]))}
        for k, v in out.items()
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--data", type=Path, default=Path("data/small/response"))
    ap.add_argument("--iterations", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    sets = load_response_set(a.data)
    results = {}
    for name in a.models:
        for n in a.iterations:
            model, _ = load_simulator(name)
            model = with_relaxation(model.eval(), n)
            key = f"{name} relax {n}"
            rep = evaluate_response([(key, model)], a.data, progress=False)
            comp = compression(model, sets, model.config.particle_radius)
            results[key] = {"summary": rep["summary"]["models"], "compression": comp}
            (a.out / f"{name}_relax{n}.md").write_text(response_markdown(rep))
            print(response_markdown(rep), json.dumps(comp), flush=True)
    (a.out / "relax.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
