"""Small file helpers shared by the dataset generator, the trainer and the evaluation."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from liphys.errors import DatasetError


def write_bytes_atomic(path: Path, data: bytes, tmp: Path | None = None) -> None:
    """Write ``data`` to a temporary name beside ``path``, flush it to disk, then rename.

    A failed write (a full disk, a read-only folder) leaves the previous ``path`` as it
    was, removes the temporary and raises ``OSError`` naming ``path``."""
    path = Path(path)
    tmp = tmp or path.with_name(path.name + ".partial")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise OSError(e.errno, e.strerror, str(path)) from e
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def finite_json(obj):
    """``obj`` with every NaN or infinite float replaced by None (JSON's null): JSON has
    no NaN, and a strict reader refuses the bare ``NaN`` Python would write."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def json_text(obj, sort_keys: bool = False) -> str:
    """Indented, strict JSON of ``obj`` (``finite_json``), with a final newline."""
    return json.dumps(finite_json(obj), indent=2, sort_keys=sort_keys, allow_nan=False) + "\n"


def write_json_atomic(path: Path, obj) -> None:
    """Write ``obj`` as indented, key-sorted, strict JSON (``json_text``) atomically
    (``write_bytes_atomic``)."""
    write_bytes_atomic(path, json_text(obj, sort_keys=True).encode())


def split_path(data, split: str) -> Path:
    """The split file ``split`` (e.g. ``"train"``) of a dataset folder, or the file given."""
    p = Path(data)
    if p.is_dir():
        p = p / f"{split}.h5"
    if not p.is_file():
        raise DatasetError(f"{p}: no such split file; give a dataset folder with {split}.h5")
    return p
