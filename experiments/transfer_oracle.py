"""The transfer table of issue 24's "ours from particles" goal, with the viscosity known:
how many rows a perfectly identified fluid would win on its own diagonal.

    .venv/bin/python experiments/transfer_oracle.py small-sysid --data data/small/response
    .venv/bin/python experiments/transfer_oracle.py small-sysid --identify data/small/identify

The goal: the fluid learned from (start a, ν_i) simulates start b = a + 1 at every ν_j,
and the diagonal i = j has the lowest one-to-one error in ≥ 5 of the 6 rows. Here a
Sys-ID model is given ν_i itself (a learned fluid can at best read its true ν), from each
column's own first frames, so the table is the bound a fluid learned into a simulator of
this accuracy can reach: where the oracle's rows are lowest off the diagonal, no
identification wins them. Also by columns (the scenes at ν_j best simulated by the ν_j
fluid), the count a row-wise confound (some scenes are easier for every fluid) leaves out.

``--identify DIR`` does the same for issue 25's identification benchmark (``liphys
generate identify``): the table of ``liphys evaluate identify`` (each fluid in the
geometry and boundary scenes at every ν, one true frame given, the one-to-one error over
the rest, averaged over ``--scenes`` scenes a set) with the model given each row's ν, the
bound on its goal of the diagonal lowest in ≥ 4 of 5 rows.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from liphys.data import ParticleSequences
from liphys.eval.identify import IDENTIFY_SETS, benchmark_viscosities
from liphys.eval.response import load_response_set
from liphys.generate.recipes import RESPONSE_VISCOSITIES, response_split
from liphys.models.simulator import batched_rollout
from liphys.stages import load_simulator
from liphys.stages.identify import per_frame_one_to_one, rollout_item


def oracle_tables(model, data: Path, starts: int, n_given: int = 2) -> list[dict]:
    """Per start a (transfer to a + 1): the 6 × 6 one-to-one table (mm) of the model
    given ν_i (rows) simulating the truth at ν_j (columns)."""
    sets = load_response_set(data)
    splits = [response_split(nu) for nu in RESPONSE_VISCOSITIES]
    names = [s["scene"] for s in sets[splits[0]]]
    out = []
    for a in range(starts):
        b = (a + 1) % len(names)
        items = []
        for nu in RESPONSE_VISCOSITIES:
            items += [_given(sets[sp][b], nu) for sp in splits]
        T = int(items[0]["pos"].shape[0])
        with torch.no_grad():
            preds = batched_rollout(model, items, n_given, T - n_given, False)
        n = len(splits)
        table = [
            [
                1000 * float(per_frame_one_to_one(
                    preds[i * n + j][n_given:], sets[sp][b]["pos"][n_given:]
                ).mean())
                for j, sp in enumerate(splits)
            ]
            for i in range(len(RESPONSE_VISCOSITIES))
        ]  # fmt: skip
        rows, cols = _counts(table)
        out.append({"start": names[a], "transfer_to": names[b], "transfer_mm": table,
                    "rows_diagonal_lowest": rows, "columns_diagonal_lowest": cols})  # fmt: skip
        print(f"{names[a]} -> {names[b]}: rows {rows} of 6, columns {cols} of 6", flush=True)
    return out


def _given(seq: dict, nu: float) -> dict:
    it = rollout_item(seq)
    it["viscosity"] = torch.full_like(it["viscosity"], nu)
    return it


def _counts(table) -> tuple[int, int]:
    t = np.asarray(table)
    rows = int(sum(int(np.argmin(t[i])) == i for i in range(len(t))))
    cols = int(sum(int(np.argmin(t[:, j])) == j for j in range(len(t))))
    return rows, cols


def identify_table(model, data: Path, scenes: int) -> dict:
    """The identification benchmark's transfer table (one-to-one mm) of the model given
    ν_i (rows) in the geometry and boundary scenes at ν_j (columns)."""
    nus = benchmark_viscosities(data)
    table = []
    for nu_i in nus:
        row = []
        for nu_j in nus:
            errs = []
            for kind in IDENTIFY_SETS:
                seqs = ParticleSequences(data / "particles" / f"{kind}_nu{nu_j:g}.h5")
                picked = [seqs[k] for k in range(min(scenes, len(seqs)))]
                T = int(picked[0]["pos"].shape[0])
                with torch.no_grad():
                    preds = batched_rollout(model, [_given(q, nu_i) for q in picked], 1, T - 1,
                                            False)  # fmt: skip
                errs += [
                    float(per_frame_one_to_one(p[1:], q["pos"][1:]).mean())
                    for p, q in zip(preds, picked, strict=True)
                ]
            row.append(1000 * float(np.mean(errs)))
        table.append(row)
        print(f"ν {nu_i:g}: " + " ".join(f"{x:7.1f}" for x in row), flush=True)
    rows, cols = _counts(table)
    return {"viscosities": nus, "transfer_mm": table, "rows_diagonal_lowest": rows,
            "columns_diagonal_lowest": cols}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="a Sys-ID model (shipped name or run folder)")
    ap.add_argument("--data", type=Path, default=None, help="liphys generate response folder")
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument(
        "--identify",
        type=Path,
        default=None,
        help="liphys generate identify folder: its transfer table instead",
    )
    ap.add_argument("--scenes", type=int, default=2, help="with --identify: scenes a set")
    ap.add_argument("--out", type=Path, default=None, help="write the tables as JSON")
    args = ap.parse_args()
    model, _ = load_simulator(args.model)
    if model.config.kind != "sysid":
        raise SystemExit(f"{args.model} is a {model.config.kind} model; give a Sys-ID model")
    model.eval()
    if args.identify is not None:
        rep = identify_table(model, args.identify, args.scenes)
        print(f"diagonal lowest: rows {rep['rows_diagonal_lowest']} of {len(rep['viscosities'])}"
              f", columns {rep['columns_diagonal_lowest']}")  # fmt: skip
        if args.out:
            args.out.write_text(json.dumps({"model": args.model, **rep}, indent=1))
        return
    if args.data is None:
        raise SystemExit("give --data (a response set) or --identify (a benchmark folder)")
    rows = oracle_tables(model, args.data, args.starts)
    nus = ", ".join(f"{x:g}" for x in RESPONSE_VISCOSITIES)
    print(f"\nrows of the fluid at ν ({nus}) lowest on their own column's scenes:")
    by_rows = sum(r["rows_diagonal_lowest"] for r in rows)
    by_cols = sum(r["columns_diagonal_lowest"] for r in rows)
    print(f"  by rows {by_rows} of {6 * len(rows)}, by columns {by_cols} of {6 * len(rows)}")
    print("\nthe first start's table (one-to-one mm; rows: the fluid's ν, columns: the scene's):")
    for nu, r in zip(RESPONSE_VISCOSITIES, rows[0]["transfer_mm"], strict=True):
        print(f"  {nu:<5g} " + " ".join(f"{x:7.1f}" for x in r))
    if args.out:
        args.out.write_text(json.dumps({"model": args.model, "starts": rows}, indent=1))


if __name__ == "__main__":
    main()
