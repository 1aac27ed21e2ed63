"""The command line, run in-process the way a user runs it."""

import os

import pytest

from liphys.cli import main


def test_generate_info_show(tmp_path, cache_dir, capsys):
    out = tmp_path / "ds"
    rc = main(
        [
            "generate",
            "particles",
            "--preset",
            "tiny",
            "--out",
            str(out),
            "--quiet",
            "--cache",
            str(cache_dir),
            "--train",
            "2",
            "--test",
            "1",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "3 simulated" in text and "train.h5: 2 scenes" in text
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert "train.h5: 2 scenes" in info  # and what a matching model needs (issue 28, 8)
    assert "particle radius 0.08 m, dt 0.02 s" in info and "25 frames" in info
    assert main(["show", str(out), "--out", str(tmp_path / "p.png")]) == 0
    png = (tmp_path / "p.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert main(["show", str(out / "train.h5"), "--out", str(tmp_path / "a.gif")]) == 0
    assert (tmp_path / "a.gif").read_bytes()[:3] == b"GIF"


@pytest.mark.parametrize(
    "argv,message",
    [
        (["generate", "particles", "--preset", "huge"], "unknown preset"),
        (["generate", "particles", "--preset", "tiny", "--radius", "-0.1"], "positive"),
        (["generate", "particles", "--preset", "tiny", "--radius", "1.5"], "no particles|fit"),
        (["generate", "particles", "--preset", "tiny", "--workers", "0"], "at least 1"),
        (["generate", "particles", "--preset", "tiny", "--viscosity", "-1", "0.4"], "viscosity"),
        (["generate", "particles", "--preset", "tiny", "--density", "500", "1e9"], "density"),
        (["generate", "particles", "--preset", "tiny", "--density", "900", "600"], "LOW HIGH"),
    ],
)
def test_bad_input_gets_a_clear_error(tmp_path, cache_dir, capsys, argv, message):
    import re

    rc = main([*argv, "--out", str(tmp_path / "x"), "--quiet", "--cache", str(cache_dir)])
    assert rc == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "x" / "train.h5").exists()


def test_show_missing_dataset(tmp_path, capsys):
    assert main(["show", str(tmp_path / "nothing")]) == 2
    assert "no such dataset" in capsys.readouterr().err


def test_terminated_generation_leaves_no_workers_and_resumes(tmp_path, cache_dir):
    """`kill PID` on a running generation: it stops, kills its workers, and resumes."""
    import signal
    import subprocess
    import sys
    import time

    from liphys.data import ParticleFile

    out = tmp_path / "ds"
    argv = [
        sys.executable,
        "-m",
        "liphys.cli",
        "generate",
        "particles",
        "--preset",
        "tiny",
        "--out",
        str(out),
        "--quiet",
        "--cache",
        str(cache_dir),
        "--train",
        "6",
        "--test",
        "0",
        "--frames",
        "150",
        "--workers",
        "1",
    ]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    # only this generation's workers: the cache is shared with the other test worker's
    while time.time() < deadline:  # one scene done and the next one's worker running
        if list((out / ".scenes").rglob("*.h5")) and _workers_alive(cache_dir, proc.pid):
            break
        time.sleep(0.02)
    assert _workers_alive(cache_dir, proc.pid)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert b"resume" in err
    done = len(list((out / ".scenes").rglob("*.h5")))
    assert 1 <= done < 6
    assert not _workers_alive(cache_dir, proc.pid)
    again = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{6 - done} simulated, {done} already done" in again.stdout
    with ParticleFile(out / "train.h5") as pf:
        assert len(pf.scenes) == 6


def _workers_alive(cache_dir, parent: int) -> list[int]:
    """PIDs of live (not zombie) liphys solver workers that use this cache and were
    started by ``parent``, read from /proc (their environment's ``LIPHYS_PARENT_PID``,
    which outlives the parent: an orphan is still found)."""
    from pathlib import Path

    from liphys.procs import PARENT_ENV

    alive = []
    for d in Path("/proc").iterdir():
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            if "liphys.sph.worker" not in cmd or str(cache_dir) not in cmd:
                continue
            state = next(line for line in (d / "status").read_text().splitlines()
                         if line.startswith("State:"))  # fmt: skip
            if "Z" in state.split()[1]:
                continue
            env = (d / "environ").read_bytes().split(b"\0")
            if f"{PARENT_ENV}={parent}".encode() in env:
                alive.append(int(d.name))
        except (OSError, ValueError, StopIteration):
            continue  # gone while being read
    return alive


def _flags() -> dict:
    import argparse

    from liphys.cli import build_parser
    from liphys.cli.reference import _commands

    out = {}
    for path, parser in _commands(build_parser(), ["liphys"]):
        flags = sorted(o for a in parser._actions for o in a.option_strings)
        key = " ".join(path[1:]) or "liphys"
        pos = sorted(a.dest for a in parser._actions if not a.option_strings
                     and not isinstance(a, argparse._SubParsersAction))  # fmt: skip
        out[key] = {"flags": flags, "positionals": pos}
    return out


def test_no_command_or_flag_is_lost():
    """Issue 26: the command line as it was before the cli package (tests/data)."""
    import json
    from pathlib import Path

    before = json.loads((Path(__file__).parent / "data" / "cli_flags.json").read_text())
    now = _flags()
    lost = [f"{cmd} {f}" for cmd, v in before.items() for f in v["flags"]
            if f not in now.get(cmd, {}).get("flags", [])]  # fmt: skip
    assert not lost, f"flags lost: {lost}"
    assert all(now[c]["positionals"] == v["positionals"] for c, v in before.items())


def test_every_option_is_documented_and_the_reference_is_current():
    import re
    from pathlib import Path

    from liphys.cli.reference import reference

    root = Path(__file__).resolve().parents[1]
    assert (root / "docs" / "CLI.md").read_text() == reference(), (
        "docs/CLI.md is stale: python -m liphys.cli.reference > docs/CLI.md"
    )
    text = (root / "README.md").read_text() + "".join(
        p.read_text() for p in (root / "docs").glob("*.md")
    )
    missing = [f"{cmd} {f}" for cmd, v in _flags().items() for f in v["flags"]
               if not re.search(re.escape(f) + r"(?![\w-])", text)]  # fmt: skip
    assert not missing, missing


def test_a_changed_preset_default_shows_in_help(monkeypatch, capsys):
    """The help reads the presets when the parser is built: no edit of the CLI."""
    from dataclasses import replace

    from liphys import presets

    small = replace(presets.SIMULATOR_PRESETS["small"], iterations=1234, noise=0.0007)
    monkeypatch.setitem(presets.SIMULATOR_PRESETS, "small", small)
    with pytest.raises(SystemExit):
        main(["train", "simulator", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "small 1234" in out and "small 0.0007" in out


def test_threads_sets_the_commands_cpu_threads(monkeypatch, capsys):
    """liphys --threads N runs the command with N torch threads and hands N on to the
    processes it starts; 0 is refused by name."""
    import torch

    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    before = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "models"]) == 0
        assert torch.get_num_threads() == 1 and os.environ["OMP_NUM_THREADS"] == "1"
    finally:
        torch.set_num_threads(before)
    assert main(["--threads", "0", "models"]) == 2
    assert "--threads 0" in capsys.readouterr().err


def test_cli_modules_stay_small_and_parsers_short():
    """Issue 26: each command-group module is at most 300 lines and no parser function
    (``_parser_*``, ``add_parsers``, ``build_parser``) is longer than about 60 lines."""
    import ast
    from pathlib import Path

    import liphys.cli

    folder = Path(liphys.cli.__file__).parent
    for f in sorted(folder.glob("*.py")):
        text = f.read_text()
        assert len(text.splitlines()) <= 300, f"{f.name}: {len(text.splitlines())} lines"
        for node in ast.walk(ast.parse(text)):
            parser = isinstance(node, ast.FunctionDef) and (
                node.name.startswith("_parser") or node.name in ("add_parsers", "build_parser")
            )
            if parser:
                n = node.end_lineno - node.lineno + 1
                assert n <= 65, f"{f.name}:{node.name} is {n} lines"


def test_evaluate_options_take_their_defaults_from_the_library_signature(tmp_path, monkeypatch):
    """Issue 26: an evaluate option is declared once, by the keyword of the function it
    fills; a changed default there shows in --help and is what the command runs."""
    import argparse
    import inspect
    import sys

    from liphys.cli import build_parser
    from liphys.cli.options import add_params, params, signature_defaults
    from liphys.eval.transfer import evaluate_transfer

    args = build_parser().parse_args(["evaluate", "transfer", "--fluid", "a=b", "--eval", "e",
                                      "--out", "o"])  # fmt: skip
    sig = inspect.signature(evaluate_transfer).parameters
    for key in ("samples", "scenes", "future_given", "unadapted", "workers"):
        assert getattr(args, key) == sig[key].default, key
    (tmp_path / "fake_lib.py").write_text(
        "def fit(x, steps: int = 7, fast: bool = True):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    helps = {"steps": "iterations", "fast": "the slow path"}

    def parse(argv):
        p = argparse.ArgumentParser()
        add_params(p, "fake_lib:fit", helps)
        return p, p.parse_args(argv)

    p, got = parse([])
    assert params(got, helps) == {"steps": 7, "fast": True}
    assert "(default 7)" in p.format_help() and "--no-fast" in p.format_help()
    assert params(parse(["--steps", "3", "--no-fast"])[1], helps) == {"steps": 3, "fast": False}
    (tmp_path / "fake_lib.py").write_text(
        "def fit(x, steps: int = 9, fast: bool = True):\n    pass\n"
    )
    signature_defaults.cache_clear()
    sys.modules.pop("fake_lib", None)
    p, got = parse([])
    assert got.steps == 9 and "(default 9)" in p.format_help()


def test_help_does_not_load_torch():
    """Building the command line reads the configs' torch-free modules (models.config,
    stages.configs) and the evaluate functions' sources, so `liphys --help` and every
    subcommand's help start in a fraction of a second (5 s when they loaded torch)."""
    import subprocess
    import sys

    code = (
        "import sys; from liphys.cli import build_parser; build_parser(); "
        "print(sorted(m for m in ('torch', 'mitsuba', 'h5py') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
