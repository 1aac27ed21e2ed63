"""Checkpoints and run folders.

A run folder holds ``config.json`` (everything the run was started with, resolved),
``log.csv`` (every loss term of every iteration) and ``checkpoints/step_NNNNNNN.pt``.
A checkpoint is written to a temporary name and renamed, so a crash never leaves a
torn file; the newest checkpoint is the one with the highest step.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import os
import pickle
from pathlib import Path, PurePath

import torch

from liphys.data.files import write_bytes_atomic
from liphys.errors import ConfigError, DatasetError, LiphysError

CHECKPOINT_FORMAT = "liphys.checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: Path, payload: dict) -> Path:
    """Write ``payload`` (tensors and plain data) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    buf = io.BytesIO()  # serialised in memory: a failed write is then a plain OSError
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **payload}, buf)
    write_bytes_atomic(path, buf.getbuffer(), tmp)  # the previous checkpoints stay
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
            "written by liphys (or shipped with it: liphys models). If it is a checkpoint "
            "of an older liphys from a source you trust, convert it once: liphys "
            f"convert-checkpoint {path} --out NEW.pt --trust"
        ) from e
    except Exception as e:  # noqa: BLE001 - torn or foreign file: say which
        raise DatasetError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise DatasetError(f"{path}: not a liphys checkpoint")
    version = ck.get("version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise DatasetError(f"{path}: damaged checkpoint (version {version!r} is not a number)")
    if version > CHECKPOINT_VERSION:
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


def save_step(run: Path, step: int, state: dict, keep: int) -> Path:
    """``run/checkpoints/step_NNNNNNN.pt`` written atomically; only the newest ``keep``
    checkpoints are kept."""
    path = save_checkpoint(Path(run) / "checkpoints" / f"step_{step:07d}.pt", state)
    for old in checkpoints(run)[:-keep]:
        old.unlink()
    return path


def reopen_log(path: Path, fields, step: int):
    """A run's ``log.csv`` opened for appending after a resume from ``step``: rows up to
    ``step`` kept, later ones (redone from the checkpoint) dropped, the header written.
    The file is replaced atomically, so a kill here keeps the kept rows. Returns the
    open file and a ``csv.DictWriter`` on it."""
    import csv

    path = Path(path)
    rows = []
    if step and path.exists():
        with path.open(newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if int(r["step"]) <= step]
    kept = io.StringIO(newline="")
    wr = csv.DictWriter(kept, fields)
    wr.writeheader()
    wr.writerows(rows)
    write_bytes_atomic(path, kept.getvalue().encode())
    fh = path.open("a", newline="")  # noqa: SIM115 - the caller closes it
    return fh, csv.DictWriter(fh, fields)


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


def _as_list(x):
    return list(x) if isinstance(x, (list, tuple)) else x


def field_defaults(cls) -> dict:
    """A dataclass's fields that have a default, by name: what a config saved before a
    field existed ran with (``config_differences``'s ``defaults``)."""
    return {f.name: _as_list(f.default) for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING}  # fmt: skip


def config_differences(
    saved: dict, requested: dict, prefix: str = "", defaults: dict | None = None
) -> list[str]:
    """The keys (dotted) whose values differ between two JSON-like configs. ``defaults``
    (the same nesting, e.g. ``{"sizes": field_defaults(SimulatorPreset)}``): a key the
    saved config does not have yet (an older liphys wrote it) is no difference when the
    request asks for its default, which is what that run ran with."""
    defaults = defaults if isinstance(defaults, dict) else {}
    out = []
    for k in sorted(set(saved) | set(requested)):
        a, b = saved.get(k), requested.get(k)
        if k not in saved and k in defaults and _as_list(b) == defaults[k]:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{k}.", defaults.get(k))
        elif _as_list(a) != _as_list(b):
            out.append(f"{prefix}{k}: {a!r} in the run, {b!r} asked")
    return out


def run_differences(saved: dict, asked: dict, defaults: dict | None = None) -> list[str]:
    """``config_differences`` between a run folder's saved config (JSON) and the config
    a command asks for, taken through JSON as the saved one was (tuples become lists)."""
    return config_differences(saved, json.loads(json.dumps(asked)), defaults=defaults)


def refuse_other_run(
    run: Path, saved: dict, asked: dict, what: str, resume: str, defaults: dict | None = None
) -> None:
    """A ``ConfigError`` naming the differing keys when the run folder ``run`` holds a run
    (``saved``) other than the one ``asked`` for; nothing when they are the same, so the
    same command run again resumes. ``resume`` says how to go on with the saved run;
    ``defaults`` as for ``config_differences``."""
    diff = run_differences(saved, asked, defaults)
    if diff:
        raise ConfigError(
            f"{run} holds another {what} ({'; '.join(diff[:4])}); choose another --out, or {resume}"
        )


MAX_SIZE = 100_000
"""No integer of a model's config is larger than this (widths, latent size, ...)."""


def _kind_problem(value, ref, key: str) -> str | None:
    """Why ``value`` is not of the kind of the default ``ref`` (JSON kinds), or None."""
    if isinstance(ref, bool) or isinstance(value, bool):
        ok = isinstance(value, bool) and isinstance(ref, bool)
    elif isinstance(ref, int):
        # every integer is a size or a count: at least 1, or 0 where the default is 0
        ok = isinstance(value, int) and value >= min(ref, 1)
    elif isinstance(ref, float):
        ok = isinstance(value, (int, float)) and math.isfinite(value)
    elif isinstance(ref, str):
        ok = isinstance(value, str)
    elif isinstance(ref, (list, tuple)):
        if not isinstance(value, (list, tuple)) or not value:
            return f"{key} is {value!r}, expected a list like {list(ref)!r}"
        r0 = ref[0] if ref else 1.0
        return next((w for v in value if (w := _kind_problem(v, r0, key))), None)
    else:
        return None
    return None if ok else f"{key} is {value!r}, expected a value like {ref!r}"


def build_checked(path: Path, ck: dict, build, defaults: dict | None = None):
    """``build(ck)`` -> a model with the checkpoint's weights, or a ``DatasetError`` that
    names the file: config values of the wrong kind (against ``defaults``, the model's
    default config), absurd sizes (refused before anything is allocated), weights that
    do not fit the model, or NaN/inf weights."""
    mc = ck.get("model_config")
    if not isinstance(mc, dict):
        raise DatasetError(f"{path}: damaged checkpoint (no model_config)")
    for key, ref in (defaults or {}).items():
        why = _kind_problem(mc[key], ref, key) if key in mc else None
        if why:
            raise DatasetError(f"{path}: damaged checkpoint (model_config: {why})")

    def sizes(x):
        if isinstance(x, dict):
            for v in x.values():
                yield from sizes(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                yield from sizes(v)
        elif isinstance(x, int) and not isinstance(x, bool):
            yield x

    big = [n for n in sizes(mc) if abs(n) > MAX_SIZE]
    if big:
        raise DatasetError(f"{path}: damaged checkpoint (a size of {big[0]} in model_config)")
    state = ck.get("model")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DatasetError(f"{path}: damaged checkpoint (its weights are not tensors)")
    bad = [k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise DatasetError(f"{path}: damaged checkpoint (NaN or infinite weights in {bad[0]})")
    try:
        return build(ck)
    except LiphysError:
        raise
    except (
        KeyError,
        TypeError,
        ValueError,
        RuntimeError,
        AttributeError,
        OverflowError,
        IndexError,
    ) as e:
        raise DatasetError(
            f"{path}: damaged checkpoint: its model cannot be built from it "
            f"({type(e).__name__}: {str(e)[:300]})"
        ) from e


def _plain(x):
    """``x`` with every object the safe unpickler refuses turned into plain data: numpy
    arrays into tensors, numpy scalars and ``str`` subclasses into Python values,
    dataclasses into dicts. Anything else unknown is an error."""
    import numpy as np

    if isinstance(x, torch.Tensor) or x is None or type(x) in (bool, int, float, str):
        return x
    if isinstance(x, dict):
        return {_plain(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):  # named tuples become lists
        items = [_plain(v) for v in x]
        return tuple(items) if type(x) is tuple else items
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, np.generic):
        return x.item()
    for plain in (bool, int, float, str):  # subclasses such as TorchVersion
        if isinstance(x, plain):
            return plain(x)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _plain(dataclasses.asdict(x))
    if isinstance(x, argparse.Namespace):  # a training script's arguments, saved whole
        return _plain(vars(x))
    if isinstance(x, PurePath):
        return str(x)
    raise DatasetError(
        f"cannot convert a {type(x).__module__}.{type(x).__name__} to plain data: no liphys "
        "version wrote one into a checkpoint (they hold tensors, numbers, strings, lists, "
        "dicts, numpy values and dataclasses), so the file was written by other code; save "
        "its weights as a plain dict of tensors instead"
    )


def convert_checkpoint(src, dst, trust: bool = False) -> Path:
    """Rewrite an older (or foreign-pickled) liphys checkpoint as plain data that the safe
    loader reads. Unpickling the source can run code, so ``trust=True`` must say that the
    file comes from a source the user trusts; the result is then checked safely."""
    src, dst = Path(src), Path(dst)
    if not trust:
        raise ConfigError(
            f"converting {src} unpickles it without the safe loader, which runs any code it "
            "holds; pass --trust only for a file from a source you trust"
        )
    if dst.resolve() == src.resolve():
        raise ConfigError("give --out another file; the original is kept")
    try:
        ck = torch.load(src, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - whatever the pickle raised: name the file
        raise DatasetError(f"{src}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise DatasetError(f"{src}: not a liphys checkpoint; nothing converted")
    plain = _plain({k: v for k, v in ck.items() if k not in ("format", "version")})
    save_checkpoint(dst, plain)
    load_checkpoint(dst)  # the safe loader reads the result
    return dst
