"""Small file helpers shared by the dataset generator, the trainer and the evaluation."""

from __future__ import annotations

import json
import os
from pathlib import Path

from liphys.errors import DatasetError


def write_json_atomic(path: Path, obj) -> None:
    """Write ``obj`` as indented, key-sorted JSON to a temporary name, then rename."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    os.replace(tmp, path)


def split_path(data, split: str) -> Path:
    """The split file ``split`` (e.g. ``"train"``) of a dataset folder, or the file given."""
    p = Path(data)
    if p.is_dir():
        p = p / f"{split}.h5"
    if not p.is_file():
        raise DatasetError(f"{p}: no such split file; give a dataset folder with {split}.h5")
    return p
