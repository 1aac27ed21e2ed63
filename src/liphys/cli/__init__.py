"""liphys: learn the hidden physical properties of a fluid from its multi-view video, then
simulate that fluid in scenes it was never seen in (Latent Intuitive Physics, ICLR 2024).

The command line is a thin shell over library functions: one module per command group,
each command's options declared once (``cli.options``)."""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys
import threading
import warnings
from pathlib import Path

from liphys.cli import evaluate, generate, learning, models, simulate, tools, train
from liphys.cli.options import initial_out
from liphys.errors import LiphysError, LiphysWarning


def _interrupt(signum, frame):
    raise KeyboardInterrupt  # SIGTERM ends a run as Ctrl-C does: workers killed, resumable


def _output_folder(args) -> Path | None:
    """The folder a long command writes, which it holds a lock on while it runs."""
    if args.cmd == "generate" and args.what in (
        "particles",
        "eval-sets",
        "video",
        "response",
        "identify",
    ):
        return args.out
    if args.cmd == "train":  # a --resume folder that does not exist is not created
        if args.resume is not None:
            return args.resume if Path(args.resume).is_dir() else None
        return args.out
    if args.cmd == "estimate-initial":
        return args.out or initial_out(args.video)
    if args.cmd == "evaluate" and args.what in ("particles", "transfer", "identify"):
        return args.out
    if args.cmd == "evaluate" and args.what == "response":
        return args.out
    if args.cmd in ("demo", "learn"):
        return args.out
    return None


def _run(args) -> int:
    import os

    folder = _output_folder(args)
    if folder is None or int(os.environ.get("RANK", "0")) != 0:  # torchrun: rank 0 holds it
        return args.func(args)
    from liphys.procs import FolderLock

    with FolderLock(folder):
        return args.func(args)


_WRITE_ERRNOS = {
    errno.ENOSPC: "the disk is full",
    errno.EDQUOT: "the disk quota is used up",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EFBIG: "the file is larger than this system allows",
}

_python_showwarning = warnings.showwarning


def _show_warning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, LiphysWarning):
        print(f"liphys: warning: {message}", file=sys.stderr)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    with warnings.catch_warnings():
        warnings.simplefilter("always", LiphysWarning)
        warnings.showwarning = _show_warning
        return _main(args)


def _threads(n: int | None) -> None:
    if n is None:
        return
    if n < 1:
        raise LiphysError(f"--threads {n}: give 1 or more")
    import torch

    os.environ["OMP_NUM_THREADS"] = str(n)  # for the processes the command starts
    torch.set_num_threads(n)


def _main(args) -> int:
    try:
        _threads(args.threads)
        return _run(args)
    except LiphysError as e:
        print(f"liphys: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of the output went away (liphys info | head)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        where = f" ({e.filename})" if e.filename else ""
        print(
            f"liphys: error: could not write{where}: {_WRITE_ERRNOS[e.errno]} ({e.strerror}). "
            "Files finished before are kept, and a half-written one never replaces them; "
            "free space or fix the folder's permissions, then run the same command again",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("liphys: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="liphys", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads for this command and the processes it starts (default: torch's, "
        "one per core; give 1 to each of two commands that share a machine, or they "
        "oversubscribe its cores and both run several times slower)",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)

    generate.add_parsers(sub)
    train.add_parsers(sub)
    learning.add_parsers(sub)
    simulate.add_parsers(sub)
    evaluate.add_parsers(sub)
    tools.add_parsers(sub)
    models.add_parsers(sub)
    return ap


if __name__ == "__main__":
    sys.exit(main())
