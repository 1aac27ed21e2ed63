"""Kill every long command at random moments, rerun it, and check it reaches the result
of an uninterrupted run (the soak behind issue 13; ``tests/test_robustness.py`` is the
short version in the suite).

    .venv/bin/python benchmarks/kill_rerun.py [--kills 3] [--rounds 1] [--threads 1]
        [--out runs/soak] [--only learn]

Commands (``tiny`` sizes): generate particles, generate eval-sets, generate video,
train simulator (probabilistic), train renderer, estimate-initial, learn (Stages B and C
through the simulator and renderer trained before). Each round draws new
kill moments (seeded by the round). With one thread the result must be bitwise equal;
with two, within ``--rtol`` (default 1e-5). Writes ``OUT/kill_rerun.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

try:
    from liphys.killtest import kill_and_rerun, liphys_argv
except ModuleNotFoundError as e:  # run with a Python that has not got liphys installed
    sys.exit(
        f"kill_rerun: {e}; run it with the project's interpreter: .venv/bin/python "
        "benchmarks/kill_rerun.py (make setup creates it)"
    )

TINY = ("--preset", "tiny", "--quiet")


def commands(work: Path) -> list[tuple[str, object]]:
    """(name, argv_for(out, cache)); later commands read the reference output of earlier
    ones, which the harness watches for changes."""
    gen = work / "particles.reference"
    video = work / "video.reference"
    return [
        (
            "particles",
            lambda o, c: liphys_argv(
                "generate", "particles", *TINY, "--out", o, "--workers", 2, "--cache", c
            ),
        ),
        (
            "eval-sets",
            lambda o, c: liphys_argv(
                "generate", "eval-sets", *TINY, "--out", o, "--workers", 2, "--cache", c
            ),
        ),
        (
            "video",
            lambda o, c: liphys_argv(
                "generate",
                "video",
                "--data",
                gen,
                "--split",
                "train",
                "--out",
                o,
                *TINY,
                "--variant",
                "scalar_rgb",
            ),
        ),
        (
            "simulator",
            lambda o, c: liphys_argv(
                "train",
                "simulator",
                "--data",
                gen,
                "--out",
                o,
                "--model",
                "probabilistic",
                "--iterations",
                60,
                *TINY,
            ),  # fmt: skip
        ),
        ("renderer", lambda o, c: liphys_argv("train", "renderer", video, "--out", o, *TINY)),
        (
            "estimate-initial",
            lambda o, c: liphys_argv("estimate-initial", video, "--out", o, *TINY),
        ),
        (
            "learn",
            lambda o, c: liphys_argv(
                "learn",
                video,
                "--simulator",
                work / "simulator.reference",
                "--renderer",
                work / "renderer.reference",
                "--out",
                o,
                *TINY,
            ),  # fmt: skip
        ),
    ]


NEEDS = {
    "video": ("particles",),
    "simulator": ("particles",),
    "renderer": ("video",),
    "estimate-initial": ("video",),
    "learn": ("simulator", "renderer"),
}
"""The commands whose reference output a command reads."""


def needed(only: list[str]) -> set[str]:
    """``only`` and every command it reads the output of, transitively."""
    out, todo = set(), list(only)
    while todo:
        name = todo.pop()
        if name not in out:
            out.add(name)
            todo.extend(NEEDS.get(name, ()))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/soak"))
    ap.add_argument("--kills", type=int, default=3, help="kills per command and round")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="OpenMP threads per command")
    ap.add_argument("--rtol", type=float, default=None, help="default: 0 with 1 thread, else 1e-5")
    ap.add_argument("--only", action="append", default=None, help="command name (repeatable)")
    args = ap.parse_args(argv)
    names = [n for n, _ in commands(Path("."))]
    unknown = sorted(set(args.only or ()) - set(names))
    if unknown:
        ap.error(f"--only {', '.join(unknown)}: choose from {', '.join(names)}")
    # a command given alone still needs the outputs it reads: those run too, unkilled
    run = needed(args.only) if args.only else set(names)
    rtol = args.rtol if args.rtol is not None else (0.0 if args.threads == 1 else 1e-5)
    rows = []
    t0 = time.perf_counter()
    for rnd in range(args.rounds):
        work = (args.out / f"round{rnd}").resolve()
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        for i, (name, argv_for) in enumerate(commands(work)):
            if name not in run:
                continue
            rep = kill_and_rerun(
                name,
                argv_for,
                work,
                args.kills if not args.only or name in args.only else 0,
                seed=1000 * rnd + i,
                threads=args.threads,
                rtol=rtol,
                beside=(".particles.h5",) if name == "video" else (),
            )
            print(rep.line(), flush=True)
            rows.append({"round": rnd, **asdict(rep), "ok": rep.ok})
    n_kills = sum(len(r["kills"]) for r in rows)
    ok = sum(r["ok"] for r in rows)
    lines = [
        f"# Kill and rerun ({args.rounds} rounds, up to {args.kills} kills per command, "
        f"{args.threads} thread(s), rtol {rtol:g})",
        "",
        "| round | command | reference s | kill moments s | reruns | orphans | result |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        k = ", ".join(f"{t:.1f}" for t in r["kills"])
        res = "same" if r["ok"] else "; ".join(r["differences"] + r["leftovers"] + r["outside"])
        lines.append(
            f"| {r['round']} | {r['name']} | {r['reference_s']:.1f} | {k} | {r['reruns']} | "
            f"{r['orphans']} | {res or 'orphans'} |"
        )
    lines += [
        "",
        f"{len(rows)} command runs, {n_kills} kills, {ok} of {len(rows)} reruns matched the "
        f"uninterrupted run; {time.perf_counter() - t0:.0f} s.",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "kill_rerun.md").write_text("\n".join(lines) + "\n")
    (args.out / "kill_rerun.json").write_text(json.dumps(rows, indent=2))
    print("\n".join(lines[-1:]))
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
