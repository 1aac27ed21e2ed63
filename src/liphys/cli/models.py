"""``liphys models`` and ``convert-checkpoint``: the shipped models and model files."""

from __future__ import annotations

from pathlib import Path


def _convert_checkpoint(args) -> int:
    from liphys.store.checkpoint import convert_checkpoint

    print(f"wrote {convert_checkpoint(args.checkpoint, args.out, trust=args.trust)}")
    return 0


def _models(args) -> int:
    from liphys.pretrained import models_markdown, shipped_models

    if args.markdown:
        print(models_markdown(), end="")
        return 0

    for name, e in shipped_models().items():
        i = e.info
        print(f"{name}: {e.kind}, particle radius {e.particle_radius:g} m ({e.file})")
        print(f"    {e.description}")
        if i.get("alias_of"):
            print(f"    the same file and figures as {i['alias_of']}:")
        if "source" in i:
            print(f"    source: {i['source']}")
        if "command" in i:
            print(f"    trained by: {i['command']}")
        ds = i.get("dataset")
        if ds:
            print(
                f"    dataset: recipe {ds['recipe_hash']}, {ds['file']} {ds['bytes']} bytes, "
                f"sha256 {ds['sha256'][:16]}..."
            )
        if "iterations" in i:
            wall = i.get("wall_s")
            w = f", {wall / 60:.0f} min of training" if wall else ""
            print(f"    {i['iterations']} iterations{w}")
        if i.get("psnr") is not None:
            print(f"    held-out PSNR {i['psnr']:.2f} dB on its training videos' last views")
        t = i.get("table2")
        if t:
            print(
                f"    Table 2 ({t.get('scenes', '?')} test scenes): d_t+1 {t['d1']:.2f} mm, "
                f"d_t+2 {t['d2']:.2f} mm, d-bar {t['dbar']:.1f} mm, escaped {t['escaped']:.1f} %"
            )
        rs = i.get("response")
        if rs:
            line = (
                f"    response set ({rs.get('starts', '?')} starts): one-to-one error at the true "
                f"nu {rs['error_mm']:.0f} mm = {rs['error_over_neighbour']:.2f}x the truth's "
                f"neighbouring-nu spread; response ratio {rs['response_ratio']:.2f}"
            )
            if rs.get("within_1.3x") is not None:
                line += (
                    f"; nu identified from particles within 1.3x for "
                    f"{100 * rs['within_1.3x']:.0f} %, Spearman >= {rs['spearman_min']:.2f}"
                )
            print(line)
        pr = i.get("probe")
        if pr:
            control = (
                f" (untrained control: {pr['untrained_r2']:.3f}, {pr['untrained_spearman']:.3f})"
                if "untrained_r2" in pr
                else ""
            )
            print(
                f"    viscosity probe: R^2 {pr['r2']:.3f}, Spearman {pr['spearman']:.3f}{control}"
            )
            if "prior_r2" in pr:
                print(f"    ... on the prior chain: R^2 {pr['prior_r2']:.3f}")
            if "untrained_r2_range" in pr:
                lo, hi = pr["untrained_r2_range"]
                line = f"    untrained controls ({pr.get('untrained_seeds', '?')} seeds): "
                line += f"R^2 {lo:.3f} to {hi:.3f}"
                if pr["r2"] <= hi:
                    line += ": the probe does not show a learned viscosity"
                print(line)
    return 0


def _parser_cc(sub) -> None:
    cc = sub.add_parser(
        "convert-checkpoint",
        help="rewrite a checkpoint of an older liphys as plain data the safe loader reads",
    )
    cc.add_argument("checkpoint", type=Path)
    cc.add_argument("--out", type=Path, required=True, help="the converted file (new)")
    cc.add_argument(
        "--trust",
        action="store_true",
        help="the file is from a source you trust (converting unpickles it unsafely)",
    )
    cc.set_defaults(func=_convert_checkpoint)


def _parser_mo(sub) -> None:
    mo = sub.add_parser("models", help="the shipped pretrained simulators, usable by name")
    mo.add_argument(
        "--markdown",
        action="store_true",
        help="their figures as one Markdown table (the one docs/RESULTS.md opens with)",
    )
    mo.set_defaults(func=_models)


def add_parsers(sub) -> None:
    """This module's commands, on the top-level subparsers."""
    _parser_cc(sub)
    _parser_mo(sub)
