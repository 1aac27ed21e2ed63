"""The command line, run in-process the way a user runs it."""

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
    while time.time() < deadline:  # one scene done and the next one's worker running
        if list((out / ".scenes").rglob("*.h5")) and _workers_alive(cache_dir):
            break
        time.sleep(0.02)
    assert _workers_alive(cache_dir)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert b"resume" in err
    done = len(list((out / ".scenes").rglob("*.h5")))
    assert 1 <= done < 6
    assert not _workers_alive(cache_dir)
    again = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"{6 - done} simulated, {done} already done" in again.stdout
    with ParticleFile(out / "train.h5") as pf:
        assert len(pf.scenes) == 6


def _workers_alive(cache_dir) -> list[int]:
    """PIDs of liphys solver workers that use this cache (read from /proc)."""
    from pathlib import Path

    alive = []
    for d in Path("/proc").iterdir():
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue
        if "liphys.sph.worker" in cmd and str(cache_dir) in cmd:
            alive.append(int(d.name))
    return alive
