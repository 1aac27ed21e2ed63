"""Checkpoints and run folders.

A run folder holds ``config.json`` (everything the run was started with, resolved),
``log.csv`` (every loss term of every iteration) and ``checkpoints/step_NNNNNNN.pt``.
A checkpoint is written to a temporary name and renamed, so a crash never leaves a
torn file; the newest checkpoint is the one with the highest step.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import torch

from liphys.errors import ConfigError, DatasetError

CHECKPOINT_FORMAT = "liphys.checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: Path, payload: dict) -> Path:
    """Write ``payload`` (tensors and plain data) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: Path, kind: str | None = None) -> dict:
    """Read a liphys checkpoint; ``kind`` (e.g. ``"simulator"``) must match what it holds."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such checkpoint")
    try:
        # The safe unpickler: tensors, numbers, strings and containers only, so a
        # checkpoint from elsewhere can never run code while it is read.
        # Earlier liphys wrote torch's version as ``TorchVersion`` (a ``str``): allowed.
        with torch.serialization.safe_globals([torch.torch_version.TorchVersion]):
            ck = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "Unsupported global" not in str(e):  # torn or foreign bytes, no refused object
            raise DatasetError(f"{path}: not a readable checkpoint (UnpicklingError: {e})") from e
        raise DatasetError(
            f"{path}: refused: the file holds objects other than tensors and plain data, "
            "which liphys never writes, so loading it could run code. Use checkpoints "
            "written by liphys (or shipped with it: liphys models)"
        ) from e
    except Exception as e:  # noqa: BLE001 - torn or foreign file: say which
        raise DatasetError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise DatasetError(f"{path}: not a liphys checkpoint")
    if ck.get("version", 0) > CHECKPOINT_VERSION:
        raise DatasetError(
            f"{path}: checkpoint version {ck['version']} is newer than this liphys "
            f"({CHECKPOINT_VERSION}); update liphys"
        )
    if kind is not None and ck.get("kind") != kind:
        raise ConfigError(
            f"{path}: holds a {ck.get('kind')!r} checkpoint ({ck.get('model_kind', '?')}), "
            f"but a {kind!r} one is needed here"
        )
    return ck


def checkpoints(run: Path) -> list[Path]:
    """A run's checkpoints, oldest first."""
    return sorted((Path(run) / "checkpoints").glob("step_*.pt"))


def latest_checkpoint(run: Path) -> Path | None:
    found = checkpoints(run)
    return found[-1] if found else None


def resolve_checkpoint(path) -> Path:
    """A run folder's newest checkpoint, or the checkpoint file given."""
    path = Path(path)
    if path.is_dir():
        last = latest_checkpoint(path)
        if last is None:
            raise DatasetError(f"{path}: the run has no checkpoint yet")
        return last
    return path


def read_run_config(run: Path) -> dict:
    """A run folder's ``config.json``, with a clear error when it is not a run folder."""
    p = Path(run) / "config.json"
    if not p.is_file():
        raise DatasetError(f"{run}: not a run folder (no config.json)")
    return json.loads(p.read_text())
