"""``liphys train``: Stage A simulators and PhysNeRF renderers."""

from __future__ import annotations

from pathlib import Path

from liphys.cli.options import add_fields, field_values, visual_preset
from liphys.errors import ConfigError


def _train(args) -> int:
    from liphys.stages import make_config, resume, start_or_resume

    if args.resume is not None:
        last = resume(args.resume, iterations=args.iterations, progress=not args.quiet)
    else:
        if args.data is None or args.out is None:
            raise ConfigError("give --data DATASET... and --out RUN (or --resume RUN)")
        from liphys.models.config import LOSS_FIELDS

        fields = field_values(args, PRESET_FIELDS + list(LOSS_FIELDS))
        if fields["window"] is not None:
            fields["window"] = tuple(fields["window"])
        if fields["init"] == "none":
            fields["init"] = ""
        config = make_config(
            args.data, kind=args.model, preset=args.preset, seed=args.seed, device=args.device,
            **fields,
        )  # fmt: skip
        last = start_or_resume(args.out, config, progress=not args.quiet)
    print(f"wrote {last}")
    return 0


def _train_renderer(args) -> int:
    from liphys.stages.renderer import make_renderer_config, train_renderer

    if args.resume is not None:
        metrics = train_renderer(args.resume, None, progress=not args.quiet)
        run = args.resume
    else:
        if not args.videos or args.out is None:
            raise ConfigError("give VIDEO... and --out RUN (or --resume RUN)")
        preset = visual_preset(args)
        cfg = make_renderer_config(
            args.videos,
            preset,
            args.preset,
            particles=args.particles,
            iterations=args.iterations,
            frames=args.frame,
            holdout_views=args.holdout_views,
            lr=args.lr,
            seed=args.seed,
            device=args.device,
            init=args.init,
            query=args.query,
        )
        metrics = train_renderer(
            args.out,
            cfg,
            rays_per_batch=preset.rays_per_batch,
            checkpoint_every=preset.renderer_checkpoint_every,
            progress=not args.quiet,
        )
        run = args.out
    which = "held-out" if metrics["heldout"] else "training"
    start = f" (from {metrics['psnr_start']:.2f} dB)" if "psnr_start" in metrics else ""
    print(f"wrote {run}: PSNR {metrics['psnr']:.2f} dB{start} on {metrics['views']} {which} views")
    return 0


def _parser_tr(sub) -> None:
    tr = sub.add_parser("train", help="train a model (Stage A simulator, PhysNeRF renderer)")
    tsub = tr.add_subparsers(dest="what", required=True)
    _parser_ts(tsub)
    _parser_trr(tsub)


PRESET_FIELDS = [
    "iterations", "batch_size", "lr", "window", "init", "noise", "noise_walk", "free_flight",
    "rotate",
    "position_grad",
    "integrator", "transition", "conserve_momentum", "antisymmetric", "relax_iterations",
    "viscosity_substeps", "velocity_input", "latent_std", "max_start", "late_share",
    "latent_lr", "freeze_transition",
    "pushforward", "pushforward_draw", "scene_draw", "compare_schedule",
]  # fmt: skip
"""The ``SimulatorPreset`` fields ``train simulator`` takes as flags."""


def _parser_ts(tsub) -> None:
    from liphys.models.config import (
        INTEGRATORS,
        LOSS_FIELDS,
        TRANSITIONS,
        VELOCITY_INPUTS,
        SimulatorConfig,
    )
    from liphys.presets import SIMULATOR_PRESETS, SimulatorPreset
    from liphys.stages.configs import PUSHFORWARD_DRAWS, SCENE_DRAWS

    ts = tsub.add_parser("simulator", help="Stage A on a particle dataset; resumable")
    ts.add_argument(
        "--data", type=Path, nargs="+", default=None,
        help="particle dataset folder (train.h5); several: their training scenes together",
    )  # fmt: skip
    ts.add_argument("--out", type=Path, default=None, help="new run folder")
    ts.add_argument("--resume", type=Path, default=None, help="go on with this run folder")
    ts.add_argument(
        "--model",
        default="probabilistic",
        help="probabilistic | global_latent | cconv | sysid | dpinet | tie | dmcf (default "
        "probabilistic; dpinet and tie need --init none)",
    )
    ts.add_argument(
        "--preset", default="small", help=f"{' | '.join(SIMULATOR_PRESETS)} (default: small)"
    )
    choices = {"integrator": INTEGRATORS, "transition": TRANSITIONS,
               "velocity_input": VELOCITY_INPUTS,
               "pushforward_draw": PUSHFORWARD_DRAWS, "scene_draw": SCENE_DRAWS}  # fmt: skip
    metavars = {"window": ("GIVEN", "PREDICTED"), "max_start": "F", "late_share": "P",
                "freeze_transition": "N",
                "relax_iterations": "N", "viscosity_substeps": "K", "free_flight": "P",
                "pushforward": "W", "compare_schedule": "M",
                "burn_in": "B", "energy_weight": "W", "latent_supervision": "W",
                "latent_supervision_prior": "W", "one_step_weight": "W",
                "one_step_frames": "N"}  # fmt: skip
    add_fields(ts, SimulatorPreset, PRESET_FIELDS, presets=SIMULATOR_PRESETS,
               choices=choices, metavars=metavars)  # fmt: skip
    add_fields(ts, SimulatorConfig, list(LOSS_FIELDS), default=SimulatorConfig(), metavars=metavars)
    ts.add_argument("--seed", type=int, default=0)
    ts.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    ts.add_argument("--quiet", action="store_true", help="no progress bar")
    ts.set_defaults(func=_train)


def _parser_trr(tsub) -> None:
    trr = tsub.add_parser(
        "renderer", help="PhysNeRF on videos with known particles (pretrain or --init fine-tune)"
    )
    trr.add_argument("videos", type=Path, nargs="*", help="video folders")
    trr.add_argument("--out", type=Path, default=None, help="new run folder")
    trr.add_argument("--resume", type=Path, default=None, help="go on with this run folder")
    trr.add_argument(
        "--particles",
        type=Path,
        action="append",
        default=None,
        help="particle file per video (default: the true particles beside each video)",
    )
    trr.add_argument(
        "--frame", type=int, action="append", default=None, help="frame to use (repeatable)"
    )
    trr.add_argument(
        "--holdout-views", type=int, default=0, help="last views of each frame kept for PSNR"
    )
    trr.add_argument("--init", type=Path, default=None, help="start from this renderer run")
    trr.add_argument("--preset", default="small", help="tiny | small | paper (default: small)")
    trr.add_argument("--iterations", type=int, default=None)
    trr.add_argument("--lr", type=float, default=None)
    trr.add_argument("--seed", type=int, default=0)
    trr.add_argument("--device", default=None, help="cpu or cuda (default: cuda when present)")
    trr.add_argument("--query", default="fused", help="ball query: fused (default) | plain")
    trr.add_argument("--quiet", action="store_true")
    trr.set_defaults(func=_train_renderer)


def add_parsers(sub) -> None:
    """This module's commands, on the top-level subparsers."""
    _parser_tr(sub)
