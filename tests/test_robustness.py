"""Safe to kill: commands killed at random and rerun reach the same result, workers die
with their parent, one writer per folder, failed writes keep the previous file."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import pytest

from liphys.cli import main
from liphys.errors import ConfigError, LiphysError
from liphys.killtest import compare_trees, kill_and_rerun, liphys_args, liphys_argv
from liphys.procs import LOCK_NAME, FolderBusyError, FolderLock

TINY = ("--preset", "tiny", "--quiet")


def test_generation_killed_at_random_reaches_the_uninterrupted_result(tmp_path):
    gen = kill_and_rerun(
        "particles",
        lambda o, c: liphys_argv(
            "generate",
            "particles",
            *TINY,
            "--out",
            o,
            "--workers",
            2,
            "--cache",
            c,
            "--train",
            2,
            "--test",
            1,
        ),  # fmt: skip
        tmp_path,
        kills=2,
        seed=3,
    )
    assert gen.ok, gen.line()
    assert gen.kills  # the kills happened, mid-run


def test_compare_trees_sees_a_changed_value(tmp_path, tiny_particles):
    import shutil

    import h5py

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(tiny_particles, a)
    shutil.copytree(tiny_particles, b)
    assert compare_trees(a, b) == []
    with h5py.File(b / "test.h5", "r+") as f:
        g = f[next(iter(f))]
        g["positions"][3, 0, 1] += 1e-6
    (b / "extra.json").write_text("{}")
    diffs = compare_trees(a, b)
    assert any("test.h5" in d and "positions" in d for d in diffs)
    assert any("extra.json" in d for d in diffs)


def _solver_workers(cache) -> list[int]:
    alive = []
    for d in os.scandir("/proc"):
        if not d.name.isdigit():
            continue
        try:
            with open(f"/proc/{d.name}/cmdline", "rb") as fh:
                cmd = fh.read().replace(b"\0", b" ").decode()
            with open(f"/proc/{d.name}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if "liphys.sph.worker" in cmd and str(cache) in cmd and state != "Z":
            alive.append(int(d.name))
    return alive


def test_solver_workers_die_when_generate_is_sigkilled(tmp_path):
    cache = tmp_path / "cache"
    argv = liphys_argv(
        "generate", "particles", *TINY, "--out", tmp_path / "ds", "--cache", cache,
        "--train", "4", "--test", "0", "--frames", "200", "--workers", "2",
    )  # fmt: skip
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not _solver_workers(cache):
        time.sleep(0.02)
    workers = _solver_workers(cache)
    assert workers, "no solver worker started"
    proc.send_signal(signal.SIGKILL)  # no handler runs: only the kernel can clean up
    proc.wait()
    t0 = time.time()
    while time.time() - t0 < 2.0 and _solver_workers(cache):
        time.sleep(0.01)
    assert not _solver_workers(cache), "solver workers outlived their parent"


def test_one_writer_per_folder_and_a_killed_holder_frees_it(tmp_path, capsys):
    out = tmp_path / "ds"
    code = (
        "import sys, time; from liphys.procs import FolderLock; "
        f"FolderLock({str(out)!r}, 'holder').acquire(); print('held', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(
        FolderBusyError, match=f"in use by another liphys command .pid {holder.pid}"
    ):
        FolderLock(out).acquire()
    argv = ["generate", "particles", *TINY, "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "in use by another liphys command" in err and "holder" in err
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written
    holder.kill()  # a stale lock: the kernel released it with its holder
    holder.wait()
    holder.stdout.close()
    with FolderLock(out) as lock:
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
    with FolderLock(out), pytest.raises(FolderBusyError):
        FolderLock(out).acquire()  # one process, two commands: still one writer


def test_the_same_train_command_resumes_and_another_is_refused(tmp_path, tiny_particles, capsys):
    run = tmp_path / "run"
    argv = ["train", "simulator", "--data", str(tiny_particles), "--out", str(run)]
    argv += ["--model", "cconv", "--iterations", "4", *TINY]
    assert main(argv) == 0
    first = (run / "checkpoints" / "step_0000004.pt").stat().st_mtime_ns
    assert main(argv) == 0  # the same command again: resumes, nothing left to do
    assert (run / "checkpoints" / "step_0000004.pt").stat().st_mtime_ns == first
    assert main([*argv, "--lr", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "holds another run" in err and "lr" in err and "--resume" in err


def test_a_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    from liphys.data import files

    target = tmp_path / "manifest.json"
    files.write_json_atomic(target, {"version": 1})

    class FullDisk:  # half the bytes reach the disk, then it is full
        def __init__(self, path, mode):
            self.fh = open(path, mode)  # noqa: SIM115

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    monkeypatch.setattr(files, "open", FullDisk, raising=False)
    with pytest.raises(OSError, match="No space left") as e:
        files.write_json_atomic(target, {"version": 2})
    assert e.value.filename == str(target)
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"version": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


def test_a_full_disk_midway_through_training_says_so_and_loses_nothing(tmp_path, tiny_particles):
    """A real failed write: a file-size limit makes the kernel refuse the checkpoint
    midway (EFBIG, as ENOSPC would). The command says what happened, the previous
    checkpoint stays, no temporary is left, and the same command then finishes."""
    import resource

    run = tmp_path / "run"
    argv = ["train", "simulator", "--data", str(tiny_particles), "--out", str(run)]
    assert main([*argv, "--model", "cconv", *TINY, "--iterations", "10"]) == 0
    first = run / "checkpoints" / "step_0000010.pt"
    size = first.stat().st_size

    def small_files():  # checkpoints need `size` bytes; allow a little more than half
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size // 2 + 1000, size // 2 + 1000))

    resume = liphys_argv("train", "simulator", "--resume", run, "--iterations", "20", "--quiet")
    r = subprocess.run(resume, capture_output=True, text=True, preexec_fn=small_files)
    assert r.returncode == 2, r.stderr
    assert "could not write" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert "run the same command again" in r.stderr
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["step_0000010.pt"]  # the good one is kept; no temporary left
    assert main(liphys_args(resume)) == 0  # the limit was the child's alone
    assert (run / "checkpoints" / "step_0000020.pt").is_file()


def test_video_folder_of_another_recipe_is_refused(tmp_path, tiny_particles):
    from liphys.presets import get_visual_preset
    from liphys.render.video import RECIPE, generate_video

    out = tmp_path / "video"
    out.mkdir()
    (out / RECIPE).write_text(json.dumps({"scene": "another"}))
    preset = get_visual_preset("tiny")
    with pytest.raises(ConfigError, match="holds another video"):
        generate_video(tiny_particles, out, preset, progress=False)
    (out / RECIPE).unlink()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not made by liphys generate video"):
        generate_video(tiny_particles, out, preset, progress=False)
    assert (out / "notes.txt").read_text() == "mine"


def test_an_older_pickled_checkpoint_is_refused_with_how_to_convert_it(
    tmp_path, tiny_particles, capsys
):
    """A checkpoint as an older liphys could have pickled it (numpy RNG state, a
    TorchVersion, a config dataclass): refused with the command that converts it; the
    converted file loads safely and gives the same model."""
    import numpy as np
    import torch

    from liphys.models import SimulatorConfig
    from liphys.stages import load_simulator, make_config, train_simulator
    from liphys.store.checkpoint import load_checkpoint

    good = train_simulator(
        tmp_path / "run", make_config(tiny_particles, "cconv", "tiny", iterations=2), False
    )
    ck = torch.load(good, weights_only=True)
    old = {
        **ck,
        "numpy_rng": np.random.default_rng(0).bit_generator.state["state"]["state"],
        "np_state": np.arange(4, dtype=np.uint32),
        "torch_version": torch.torch_version.TorchVersion("2.3.0"),
        "model_config_object": SimulatorConfig.from_dict(ck["model_config"]),
    }
    legacy = tmp_path / "legacy.pt"
    torch.save(old, legacy)
    with pytest.raises(LiphysError, match="liphys convert-checkpoint .* --trust"):
        load_checkpoint(legacy)
    new = tmp_path / "converted.pt"
    assert main(["convert-checkpoint", str(legacy), "--out", str(new)]) == 2  # no --trust
    assert "source you trust" in capsys.readouterr().err and not new.exists()
    assert main(["convert-checkpoint", str(legacy), "--out", str(new), "--trust"]) == 0
    a, _ = load_simulator(good)
    b, _ = load_simulator(new)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    assert load_checkpoint(new)["np_state"].tolist() == [0, 1, 2, 3]
    # issue 28 (11): a script's argparse.Namespace and paths become plain data; an object
    # no liphys wrote is refused, saying so
    import argparse

    torch.save({**old, "args": argparse.Namespace(lr=1e-3, out=Path("runs/x"))}, legacy)
    assert main(["convert-checkpoint", str(legacy), "--out", str(new), "--trust"]) == 0
    assert load_checkpoint(new)["args"] == {"lr": 1e-3, "out": "runs/x"}
    torch.save({**old, "thing": Fraction(1, 3)}, legacy)
    assert main(["convert-checkpoint", str(legacy), "--out", str(new), "--trust"]) == 2
    assert "no liphys version wrote one" in capsys.readouterr().err


def test_a_log_killed_before_its_header_reached_the_disk_is_started_again(tmp_path, tiny_particles):
    """Found by the soak: a kill between creating log.csv and its first flush left an
    empty log, and the resumed run appended rows without a header."""
    import shutil

    from liphys.stages import make_config, resume, train_simulator
    from liphys.stages.stage_a import LOG_FIELDS

    run = tmp_path / "run"
    train_simulator(run, make_config(tiny_particles, "cconv", "tiny", iterations=6), False, 2)
    (run / "log.csv").write_text("")  # as the kill left it: created, nothing flushed
    shutil.rmtree(run / "checkpoints")
    resume(run, progress=False)
    lines = (run / "log.csv").read_text().splitlines()
    assert lines[0] == ",".join(LOG_FIELDS) and len(lines) == 7


def test_progress_written_to_a_file_is_plain_lines(monkeypatch):
    """A log (not a terminal) gets whole lines, no carriage-return flood."""
    import io

    from liphys import progress

    monkeypatch.setattr(progress, "LINE_SECONDS", 0.0)
    out = io.StringIO()
    bar = progress.tqdm(total=5, desc="stage", unit="it", file=out)
    for _ in range(5):
        bar.update(1)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text and text.endswith("\n")
    lines = text.splitlines()
    assert any("5/5" in ln for ln in lines) and lines[0].startswith("stage:")
    assert all(ln.strip() for ln in lines)
    # A postfix set at every step does not force a line per step (the renderer's and
    # Stage A's bars do that), once lines are LINE_SECONDS apart.
    monkeypatch.setattr(progress, "LINE_SECONDS", 3600.0)
    out = io.StringIO()
    bar = progress.tqdm(total=200, desc="stage", file=out)
    for i in range(200):
        bar.update(1)
        bar.set_postfix(loss=f"{i:.1f}")
        bar.set_description(f"stage {i}")
    bar.close()
    assert len(out.getvalue().splitlines()) <= 3, out.getvalue()


def test_a_kill_during_the_first_atomic_write_leaves_a_folder_a_rerun_takes(tmp_path):
    """Found by benchmarks/kill_rerun.py: a kill while dataset.json was being written left
    only its temporary file, and the rerun refused the folder as foreign."""
    from liphys.procs import holds_files

    (tmp_path / LOCK_NAME).write_text("{}")
    (tmp_path / "dataset.json.partial").write_text("{")
    (tmp_path / "f000_v00.partial.png").write_bytes(b"")
    assert not holds_files(tmp_path)
    (tmp_path / "notes.txt").write_text("a user's file")
    assert holds_files(tmp_path)
