"""The arithmetic a learned simulator's frame needs: multiply-adds of every continuous
convolution (the cell-feature GEMM, N x k^3 C_in x C_out, with C_out padded to the GEMM's
16-column panels, and the scatter, 8 corners x C_in a pair; for a narrow output layer the
output-first order the fused path takes) once each and of the dense layers, on
the small Dam Break of ``bench_simulator.py`` over its frames, and the time that arithmetic
takes at a given multiply-add rate. It is the floor under the rollout's time on one core:
a frame cannot be faster than its GEMMs at the core's FMA peak.

    cd benchmarks && ../.venv/bin/python cconv_flops.py --kinds cconv probabilistic --gfma 69

``--gfma``: multiply-adds per second of one core, in billions (the development machine's
Zen 5 core: 138 GFLOP/s of 512-bit FMAs in a register-only loop, so 69).
"""

from __future__ import annotations

import argparse

import torch

from bench_simulator import dam_break_item  # noqa: E402 - run from benchmarks/
from liphys.models import SceneBatch, SimulatorConfig, build_simulator
from liphys.models.cconv_net import Neighbourhoods
from liphys.ops import ContinuousConv
from liphys.presets import get_simulator_preset


def frame_fmas(model, item, frame: int) -> dict[str, float]:
    """Multiply-adds of one transition call at ``item``'s frame ``frame``, by kind."""
    pos = item["pos"][frame]
    batch = SceneBatch.from_samples([dict(item, pos=item["pos"][:1])], model.config.radius)
    nbh = Neighbourhoods.search(pos, batch, model.config.radius)
    n, pairs = pos.shape[0], {"fluid": nbh.fluid.query_index.numel(),
                              "box": nbh.boundary.query_index.numel()}  # fmt: skip
    out = {"gemm": 0.0, "scatter": 0.0, "dense": 0.0}
    for name, m in model.named_modules():
        if isinstance(m, ContinuousConv):
            kz, ky, kx, cin, cout = m.weight.shape
            p = pairs["box" if "box" in name else "fluid"]
            if m._gather(cin):  # output-first: features times every cell's weights, then
                out["gemm"] += n * cin * kz * ky * kx * cout  # a gather per pair
                out["scatter"] += p * 8 * cout
            else:
                out["gemm"] += n * kz * ky * kx * cin * (-(-cout // 16) * 16)
                out["scatter"] += p * 8 * cin
        elif isinstance(m, torch.nn.Linear):
            out["dense"] += n * m.in_features * m.out_features
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kinds", nargs="+", default=["cconv", "probabilistic"])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--gfma", type=float, default=69.0)
    args = ap.parse_args()
    item = dam_break_item("small", args.frames)
    sizes = get_simulator_preset("small")
    for kind in args.kinds:
        cfg = SimulatorConfig(kind=kind, particle_radius=item["particle_radius"], dt=item["dt"],
                              channels=sizes.channels, encoder_channels=sizes.encoder_channels,
                              gru_hidden=sizes.gru_hidden)  # fmt: skip
        model = build_simulator(cfg)
        frames = range(2, args.frames)
        tot = {"gemm": 0.0, "scatter": 0.0, "dense": 0.0}
        for f in frames:
            for k, v in frame_fmas(model, item, f).items():
                tot[k] += v / len(frames)
        all_ = sum(tot.values())
        print(f"{kind}: {all_ / 1e6:.0f} M multiply-adds a frame (GEMM {tot['gemm'] / 1e6:.0f} M, "
              f"scatter {tot['scatter'] / 1e6:.0f} M, dense {tot['dense'] / 1e6:.0f} M): "
              f"{1e3 * all_ / (args.gfma * 1e9):.1f} ms at {args.gfma:g} G a second")  # fmt: skip


if __name__ == "__main__":
    main()
