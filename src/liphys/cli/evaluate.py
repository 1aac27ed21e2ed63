"""``liphys evaluate`` particles, transfer and response: the paper's tables and the response
yardstick."""

from __future__ import annotations

import re
from pathlib import Path

from liphys.cli import diagnose
from liphys.errors import ConfigError


def _evaluate(args) -> int:
    from liphys.cli.options import params
    from liphys.eval import evaluate_runs

    _, md = evaluate_runs(
        args.runs, data=args.data, preset=args.preset, out=args.out, progress=not args.quiet,
        scenes=args.scenes, samples=args.samples, rollout_steps=args.steps,
        **params(args, EP_PARAMS),
    )  # fmt: skip
    print(md, end="")
    print(f"wrote {args.out / 'table2.md'}, table2.csv, table2.json, rollouts/ and rollouts.png")
    return 0


def _evaluate_transfer(args) -> int:
    from liphys.cli.options import params
    from liphys.eval.transfer import evaluate_transfer, table_markdown

    fluids = {}
    for item in args.fluid:
        tag, sep, path = item.partition("=")
        if not sep or not tag or not path:
            raise ConfigError(f"--fluid {item!r}: write PROPS=FLUID, e.g. rho1000_nu0.08=FLUID")
        fluids[tag] = Path(path)
    also: dict[str, dict[str, Path]] = {}
    for item in args.also or []:
        label, sep, rest = item.rpartition(":")
        tag, sep2, path = rest.partition("=")
        if not (sep and sep2 and label and tag and path):
            raise ConfigError(f"--also {item!r}: write LABEL:PROPS=FLUID")
        also.setdefault(label, {})[tag] = Path(path)
    tables = evaluate_transfer(
        fluids,
        args.eval,
        args.out,
        baselines=tuple(args.baseline or ["small-cconv"]),
        progress=not args.quiet,
        also=also,
        **params(args, ET_PARAMS),
    )
    for name, rows in tables.items():
        if rows:
            print(f"{name}:\n{table_markdown(rows)}")
    names = ", ".join(f"{t}.md" for t, rows in tables.items() if rows)
    print(f"wrote {args.out}/{names} (and .csv, .json), one folder per set")
    return 0


def _evaluate_response(args) -> int:
    from liphys.cli.options import field_pairs
    from liphys.data.files import write_bytes_atomic, write_json_atomic
    from liphys.eval.response import (
        evaluate_response,
        learned_markdown,
        learned_report,
        response_markdown,
    )
    from liphys.stages import load_simulator
    from liphys.stages.stage_b import StageBConfig
    from liphys.viz import response_figure

    stage_b = field_pairs(StageBConfig, args.learn_b, "--learn-b")
    models = []
    for name in args.models:
        model, _ = load_simulator(name, args.device)
        models.append((str(name), model.eval()))
    if args.learn and args.out is None:
        raise ConfigError("--learn keeps the fluids it learns under --out; give --out")
    report = evaluate_response(
        models, args.data, args.n_given, identify=not args.no_identify, progress=not args.quiet,
        identify_by=tuple(args.identify_by or ["particles"]), identify_starts=args.identify_starts,
        identify_horizon=args.identify_horizon,
    )  # fmt: skip
    md = response_markdown(report)
    for name, model in models if args.learn else ():
        if not model.probabilistic:
            continue
        folder = args.out / "learned" / re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("_")
        rep = learned_report(
            name, args.data, folder, args.learn, args.frames, args.n_given,
            preset=args.preset, progress=not args.quiet,
            stage_b=stage_b or None,
        )  # fmt: skip
        report["models"][name]["learned"] = rep
        md += "\n" + learned_markdown(rep)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.out / "response.json", report)
        write_bytes_atomic(args.out / "response.md", md.encode())
        write_bytes_atomic(args.out / "response.png", response_figure(report))
        md += f"\nwrote {args.out}/response.json, response.md and response.png\n"
    print(md, end="")
    return 0


def _parser_ev(sub) -> None:
    ev = sub.add_parser("evaluate", help="evaluate trained models (Table 2, renderer PSNR)")
    esub = ev.add_subparsers(dest="what", required=True)
    _parser_ep(esub)
    diagnose._parser_eq(esub)
    _parser_eR(esub)
    _parser_et(esub)
    _parser_ei(esub)
    diagnose._parser_ew(esub)
    diagnose._parser_er(esub)


EP = "liphys.eval.particles:evaluate_runs"
EP_PARAMS = {
    "keep_rollouts": "scenes whose rollouts are saved",
    "constant_velocity": "leave out the no-learning baseline",
    "latent_means": "also run latent models on their latent means (no sampling)",
    "clamped": "also rows whose rollouts are pushed back into the container (a diagnostic)",
    "device": "cpu or cuda",
    "workers": "scenes evaluated in parallel, one process and thread each (CPU; same numbers)",
}
EP_FLAGS = {"keep_rollouts": "rollouts"}
EP_FIELDS = {"eval_scenes": "scenes", "eval_samples": "samples", "rollout_steps": "steps"}
"""The ``SimulatorPreset`` fields ``evaluate particles`` overrides, and their flags."""


def _parser_ep(esub) -> None:
    from liphys.cli.options import add_fields, add_params
    from liphys.presets import SIMULATOR_PRESETS, SimulatorPreset

    ep = esub.add_parser("particles", help="particle-space errors on the held-out test scenes")
    ep.add_argument("runs", type=Path, nargs="*", help="run folders of liphys train simulator")
    ep.add_argument("--data", type=Path, default=None, help="dataset (default: the first run's)")
    ep.add_argument("--out", type=Path, required=True, help="folder for the table and rollouts")
    ep.add_argument("--preset", default=None, help="evaluation sizes (default: the run's)")
    add_fields(ep, SimulatorPreset, list(EP_FIELDS), presets=SIMULATOR_PRESETS, flags=EP_FIELDS,
               helps={"eval_scenes": "test scenes evaluated", "eval_samples": "latent samples",
                      "rollout_steps": "predicted frames"})  # fmt: skip
    add_params(ep, EP, EP_PARAMS, flags=EP_FLAGS)
    ep.add_argument("--quiet", action="store_true")
    ep.set_defaults(func=_evaluate)


ER = "liphys.eval.response:evaluate_response"
ER_LEARN = "liphys.eval.response:learned_report"


def _parser_eR(esub) -> None:
    from liphys.cli.options import add_params

    eR = esub.add_parser(
        "response",
        help="one-to-one error beside what viscosity does, and the response to viscosity, on "
        "a response set (liphys generate response)",
    )
    eR.add_argument("models", nargs="+", help="run folders, checkpoints or shipped names")
    eR.add_argument("--data", type=Path, required=True, help="liphys generate response folder")
    eR.add_argument("--out", type=Path, default=None, help="folder for response.json/.md/.png")
    add_params(eR, ER, {"n_given": "given frames of a rollout"}, flags={"n_given": "given"})
    eR.add_argument(
        "--no-identify",
        action="store_true",
        help="skip fitting a Sys-ID model's viscosity to each scene's perfect particles",
    )
    eR.add_argument(
        "--identify-by",
        action="append",
        choices=("particles", "silhouette"),
        default=None,
        help="what identification fits: the one-to-one particle error (default) or "
        "Gaussian-splat silhouettes of the true particles, perfect masks from 5 cameras "
        "(repeatable)",
    )
    add_params(eR, ER, {"identify_starts": "identify on the first N starts only (default: all)",
                        "identify_horizon": "identify by particles in pieces of H frames, each "
                        "from the truth's frames before it (multiple shooting, as learn "
                        "PARTICLES --method sysid; silhouettes stay one rollout); 0: one "
                        "rollout from the first frame"},
               metavars={"identify_starts": "N", "identify_horizon": "H"})  # fmt: skip
    eR.add_argument(
        "--learn",
        type=int,
        default=0,
        metavar="N",
        help="for each latent model: learn a fluid from the particles of each of the first N "
        "starts at every viscosity (liphys learn PARTICLES, kept under OUT/learned), read "
        "the viscosity from its latents and transfer it to the next start (default 0: none)",
    )
    add_params(eR, ER_LEARN, {"frames": "frames a learned fluid observes"},
               flags={"frames": "learn-frames"})  # fmt: skip
    eR.add_argument(
        "--learn-b",
        nargs="+",
        default=None,
        metavar="FIELD=VALUE",
        help="Stage B settings of --learn, as learn's --b-* flags name them (e.g. "
        "latent_search=true gradients=batched frames_per_step=8 refresh_every=5)",
    )
    add_params(eR, ER_LEARN, {"preset": "the learn preset of --learn: tiny | small | paper"})
    eR.add_argument("--device", default="cpu")
    eR.add_argument("--quiet", action="store_true")
    eR.set_defaults(func=_evaluate_response)


ET = "liphys.eval.transfer:evaluate_transfer"
ET_PARAMS = {
    "samples": "samples of latent models",
    "scenes": "scenes per set (default: all)",
    "future_given": "Table 4: true frames given before the rollout (default: five sixths of "
    "the cuboid scene's frames, the paper's 50 of 60)",
    "unadapted": "skip the unadapted Stage A row",
    "workers": "scenes evaluated in parallel, one process each",
}


def _parser_et(esub) -> None:
    from liphys.cli.options import add_params

    et = esub.add_parser(
        "transfer",
        help="Tables 3 and 4: learned fluids on novel geometries, boundaries and the future",
    )
    et.add_argument(
        "--fluid", action="append", required=True, metavar="PROPS=FLUID",
        help="a learned fluid and the property set of its video, e.g. rho1000_nu0.08=FLUID "
        "(repeat for each set; twofluid=FLUID: Section 5.3's two fluids, learned with learn "
        "--bodies 2)",
    )  # fmt: skip
    et.add_argument("--eval", type=Path, required=True, help="liphys generate eval-sets folder")
    et.add_argument(
        "--baseline", action="append", default=None,
        help="a baseline run or shipped name (repeatable; default small-cconv)",
    )  # fmt: skip
    et.add_argument(
        "--also", action="append", default=None, metavar="LABEL:PROPS=FLUID",
        help="a row that differs by property set, e.g. 'Sys-ID:rho1000_nu0.08=FLUID' "
        "(repeat for each set)",
    )  # fmt: skip
    add_params(et, ET, ET_PARAMS)
    et.add_argument("--out", type=Path, required=True)
    et.add_argument("--quiet", action="store_true")
    et.set_defaults(func=_evaluate_transfer)


def _evaluate_identify(args) -> int:
    from liphys.cli.options import params
    from liphys.eval.identify import evaluate_identify

    rep = evaluate_identify(args.fluids, args.data, args.out, progress=not args.quiet,
                            **params(args, EI_PARAMS))  # fmt: skip
    for m, s in rep["methods"].items():
        fit = "no viscosity read" if s["mean_abs_dlog10"] is None else (
            f"mean |dlog10 nu| {s['mean_abs_dlog10']:.3f}, Spearman {s['spearman']}"
        )  # fmt: skip
        own = "" if s["own_lowest_one"] is None else (
            f", rows lowest at their own nu {s['own_lowest_one']}, columns best by their own "
            f"fluid {s['own_best_column_one']} of {s['columns']} (one-to-one)"
        )  # fmt: skip
        print(f"{m}: {s['fluids']} fluids, {fit}{own}")
    print(f"wrote {args.out}/identify.md, identify.json and identify.png")
    return 0


EI = "liphys.eval.identify:evaluate_identify"
EI_PARAMS = {
    "scenes": "scenes per set (default: all)",
    "samples": "latent samples (1: the means)",
    "workers": "scenes evaluated in parallel, one process each",
    "transfer": "--no-transfer: the fitted viscosities alone, in seconds, without the "
    "transfer table (each fluid in the benchmark's scenes at every nu)",
}


def _parser_ei(esub) -> None:
    from liphys.cli.options import add_params

    ei = esub.add_parser(
        "identify",
        help="the identification benchmark from video: fitted against true viscosity, and "
        "each learned fluid in the benchmark's scenes at every viscosity",
    )
    ei.add_argument("fluids", type=Path, nargs="+", help="fluid folders (liphys learn VIDEO)")
    ei.add_argument("--data", type=Path, required=True, help="liphys generate identify folder")
    ei.add_argument("--out", type=Path, required=True, help="folder for identify.md/.json/.png")
    add_params(ei, EI, EI_PARAMS)
    ei.add_argument("--quiet", action="store_true")
    ei.set_defaults(func=_evaluate_identify)


def add_parsers(sub) -> None:
    """This module's commands, on the top-level subparsers."""
    _parser_ev(sub)
