"""``liphys evaluate`` probe, sweep and renderer: what a model has learned, read out."""

from __future__ import annotations

from pathlib import Path

from liphys.errors import ConfigError


def _sweep(args) -> int:
    from liphys.data.files import write_json_atomic
    from liphys.stages.learn import sysid_sweep

    res = sysid_sweep(
        args.fluid, args.simulator, args.viscosity, args.density, args.rays, not args.quiet
    )
    for r in res["rows"]:
        print(f"viscosity {r['viscosity']:.4g}: photometric {r['photometric']:.6f}")
    print(f"best: viscosity {res['best_viscosity']:.4g}")
    if args.out:
        write_json_atomic(args.out, res)
    return 0


def _probe(args) -> int:
    from liphys.data.files import write_json_atomic
    from liphys.eval.probe import viscosity_probe
    from liphys.stages import load_simulator

    def untrained(config, seed):  # the same architecture with fresh weights
        import torch

        from liphys.models import build_simulator

        torch.manual_seed(seed)
        return build_simulator(config).eval()

    model, meta = load_simulator(args.run)
    if args.untrained:
        model = untrained(model.config, args.seed)
    data = args.data
    if data is None:
        tc = meta.get("train_config") or {}
        if not tc.get("data"):
            raise ConfigError("give --data: the model does not say which dataset it saw")
        data = Path(tc["data"][0]).parent
    res = viscosity_probe(
        model, data, args.train_scenes, args.test_scenes, args.frames, not args.quiet, args.chain
    )
    res["model"] = str(args.run) + (" (untrained control)" if args.untrained else "")
    print(
        f"viscosity probe of {res['model']} ({args.chain}): R^2 {res['r2']:.3f}, "
        f"Spearman {res['spearman']:.3f} "
        f"on {_fluids(res, 'test')} (fit on {_fluids(res, 'train')}, "
        f"{res['frames']} frames each)"
    )
    if "dimension_0" in res:
        d0 = res["dimension_0"]
        print(
            f"  latent dimension 0 read as the ν it applies, no probe: Spearman "
            f"{d0['spearman']:.3f}, median |Δlog10 ν| {d0['median_abs_dlog10']:.3f}, "
            f"{100 * d0['within_1.3x']:.0f} % within 1.3x, readings "
            f"{d0['read_range'][0]:.4f}-{d0['read_range'][1]:.4f}"
        )
    if args.controls:
        res["controls"] = []
        for seed in range(args.seed, args.seed + args.controls):
            fresh = untrained(model.config, seed)
            c = viscosity_probe(
                fresh, data, args.train_scenes, args.test_scenes, args.frames, False, args.chain
            )
            res["controls"].append({"seed": seed, "r2": c["r2"], "spearman": c["spearman"]})
        r2s = [c["r2"] for c in res["controls"]]
        print(
            f"  untrained controls ({args.controls} seeds from {args.seed}): R^2 "
            f"{min(r2s):.3f} to {max(r2s):.3f}, mean {sum(r2s) / len(r2s):.3f}"
        )
    if args.fluid:
        from liphys.eval.probe import fluid_viscosities

        res["fluids"] = fluid_viscosities(res["coef"], args.fluid)
        for r in res["fluids"]:
            got = ", ".join(f"{k} {r[k]:.4f}" for k in ("stage_b", "stage_c") if k in r)
            print(f"  {r['fluid']}: probe viscosity {got}")
    if args.out is not None:
        write_json_atomic(args.out, res)
    return 0


def _fluids(res: dict, split: str) -> str:
    """What a probe read: '60 test scenes', or '120 fluids of 60 test scenes'."""
    scenes, fluids = res[f"{split}_scenes"], res[f"{split}_fluids"]
    where = f"{scenes} {'training' if split == 'train' else 'test'} scenes"
    return where if fluids == scenes else f"{fluids} fluids of {where}"


def _evaluate_renderer(args) -> int:
    from liphys.stages.renderer import evaluate_renderer

    m = evaluate_renderer(args.run, args.video, args.particles, args.frame, args.view, args.device)
    per = ", ".join(f"{p:.2f}" for p in m["per_view"])
    print(
        f"PSNR {m['psnr']:.2f} dB over views {m['views']} ({per}) from {m['n_particles']} "
        f"particles of {args.particles}"
    )
    return 0


def _parser_eq(esub) -> None:
    eq = esub.add_parser("probe", help="linear probe of viscosity from a latent model's latents")
    eq.add_argument("run", type=Path, help="run folder, checkpoint or shipped model name")
    eq.add_argument("--data", type=Path, default=None, help="dataset (default: the run's)")
    eq.add_argument("--train-scenes", type=int, default=200, help="scenes the probe is fit on")
    eq.add_argument("--test-scenes", type=int, default=None, help="test scenes (default all)")
    eq.add_argument("--frames", type=int, default=50, help="frames the posterior reads")
    eq.add_argument(
        "--chain",
        choices=("posterior", "prior"),
        default="posterior",
        help="whose latent means are probed (default: the posterior's, as in training)",
    )
    eq.add_argument("--out", type=Path, default=None, help="write the result as JSON")
    eq.add_argument(
        "--untrained",
        action="store_true",
        help="control: probe the same architecture with fresh weights (seeded by --seed)",
    )
    eq.add_argument(
        "--controls",
        type=int,
        default=0,
        metavar="N",
        help="also probe N untrained copies of the architecture (seeds from --seed): random "
        "features of the flow already reveal some viscosity, so compare against these",
    )
    eq.add_argument(
        "--fluid", type=Path, action="append", default=None,
        help="also read the viscosity of a learned fluid (liphys learn folder; repeatable)",
    )  # fmt: skip
    eq.add_argument("--seed", type=int, default=0)
    eq.add_argument("--quiet", action="store_true")
    eq.set_defaults(func=_probe)


def _parser_ew(esub) -> None:
    ew = esub.add_parser(
        "sweep", help="which viscosity of a Sys-ID model best explains a learned fluid's video"
    )
    ew.add_argument("fluid", type=Path, help="a liphys learn folder (its first frame, renderer)")
    ew.add_argument("--simulator", default="small-sysid", help="Sys-ID model (default small-sysid)")
    ew.add_argument(
        "--viscosity", type=float, nargs="+",
        default=[0.02, 0.04, 0.065, 0.08, 0.12, 0.2, 0.3],
    )  # fmt: skip
    ew.add_argument("--density", type=float, default=1000.0)
    ew.add_argument("--rays", type=int, default=2048, help="fixed rays per frame")
    ew.add_argument("--out", type=Path, default=None, help="write the curve as JSON")
    ew.add_argument("--quiet", action="store_true")
    ew.set_defaults(func=_sweep)


def _parser_er(esub) -> None:
    er = esub.add_parser("renderer", help="PSNR of a renderer on a video, from given particles")
    er.add_argument("run", type=Path, help="renderer run folder (or checkpoint)")
    er.add_argument("--video", type=Path, required=True)
    er.add_argument("--particles", type=Path, required=True, help="particle file")
    er.add_argument("--frame", type=int, default=0)
    er.add_argument("--view", type=int, action="append", default=None, help="view (repeatable)")
    er.add_argument("--device", default="cpu")
    er.set_defaults(func=_evaluate_renderer)
