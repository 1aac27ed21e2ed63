"""Safe to kill: training, video generation, the renderer, the first frame, learn and
simulate, each killed at random and rerun, reach the uninterrupted result (in its own
file so that the test workers run it beside test_robustness.py's tests). Each command
is forked from a ``Forker`` that has imported torch once, a pair of them for the whole
file (the soak, benchmarks/kill_rerun.py, starts a new interpreter a run, and so does
test_robustness.py's generation test, whose command imports no torch)."""

import time
from pathlib import Path

import pytest

from liphys.killtest import kill_and_rerun, liphys_argv

TINY = ("--preset", "tiny", "--quiet")

SMALL_VIDEO = ("--preset", "tiny", "--quiet", "--frames", "2", "--views", "3", "--size", "24")


def test_training_killed_at_random_reaches_the_uninterrupted_result(tmp_path, tiny_particles):
    sim = kill_and_rerun(
        "simulator",
        lambda o, c: liphys_argv(
            "train", "simulator", "--data", tiny_particles, "--out", o, "--model", "sysid", *TINY
        ),
        tmp_path,
        kills=2,
        seed=4,
        fork=True,
    )
    assert sim.ok, sim.line()
    assert sim.kills  # the kills happened, mid-run
    assert (tmp_path / "simulator.killed" / "checkpoints").is_dir()


def test_the_visual_commands_killed_reach_the_uninterrupted_result(tmp_path, tiny_particles):
    """The visual side's long commands, one kill each (the soak, benchmarks/kill_rerun.py,
    kills each several times), in one test: each command's uninterrupted reference is the
    next one's input (the video, the renderer trained on it, the fluid learned with
    both), as a user would chain them."""
    video = kill_and_rerun(
        "video",
        lambda o, c: liphys_argv(
            "generate",
            "video",
            "--data",
            tiny_particles,
            "--out",
            o,
            *SMALL_VIDEO,
            "--workers",
            2,
            "--variant",
            "scalar_rgb",
        ),  # fmt: skip
        tmp_path,
        kills=1,
        seed=5,
        fork=True,
        beside=(".particles.h5",),
    )
    assert video.ok, video.line()
    src = tmp_path / "video.reference"
    renderer = kill_and_rerun(
        "renderer",
        lambda o, c: liphys_argv("train", "renderer", src, "--out", o, *TINY),
        tmp_path,
        kills=1,
        seed=6,
        fork=True,
    )
    assert renderer.ok, renderer.line()
    first = kill_and_rerun(
        "initial",
        lambda o, c: liphys_argv("estimate-initial", src, "--out", o, *TINY),
        tmp_path,
        kills=1,
        seed=7,
        fork=True,
    )
    assert first.ok, first.line()
    # learn (first frame, renderer fine-tune, Stages B and C) and simulate (issue 28, 4)
    from liphys.stages import make_config, train_simulator

    trained = tmp_path / "renderer.reference"
    sim = tmp_path / "sim"
    train_simulator(sim, make_config(tiny_particles, "probabilistic", "tiny", iterations=2), False)
    learned = kill_and_rerun(
        "learn",
        lambda o, c: liphys_argv(
            "learn", src, "--simulator", sim, "--renderer", trained, "--out", o, *TINY
        ),
        tmp_path,
        kills=1,
        seed=8,
        fork=True,
    )
    assert learned.ok, learned.line()
    assert (tmp_path / "learn.killed" / "initial" / "initial.png").is_file()
    fluid = tmp_path / "learn.reference"
    simulated = kill_and_rerun(
        "simulate",
        lambda o, c: liphys_argv(
            "simulate",
            fluid,
            "--body",
            "sphere",
            "--frames",
            6,
            "--out",
            Path(o) / "s.h5",
            "--quiet",
        ),
        tmp_path,
        kills=1,
        seed=9,
        fork=True,
    )
    assert simulated.ok, simulated.line()


def test_a_forked_command_reports_its_error_and_has_its_own_hash_seed(tmp_path):
    """The forked runs of the kill tests: a failing command's status and stderr come back
    as a new interpreter's would, and the reference's forker hashes strings differently
    from the attempts' (so set order cannot make two runs agree by accident)."""
    import os

    from liphys.killtest import _run, forker

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    ref, attempt = forker("reference", env, "liphys.cli"), forker("attempt", env, "liphys.cli")
    assert ref.hash_seed != attempt.hash_seed
    argv = liphys_argv(
        "simulate", tmp_path / "no-fluid", "--body", "sphere", "--out", tmp_path / "s.h5"
    )
    for kill_at in (None, 60.0):  # uninterrupted, and an attempt that fails before its kill
        t0 = time.perf_counter()
        with pytest.raises(RuntimeError, match=r"exited with 2:\n.*liphys: error: .*no-fluid"):
            _run(argv, env, tmp_path, kill_at, 120, attempt)
        assert time.perf_counter() - t0 < 30  # its exit was read at once, however fast
    assert not (tmp_path / "s.h5").exists()
