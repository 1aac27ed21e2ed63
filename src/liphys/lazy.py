"""Package names that load on first use (PEP 562): a package whose ``__init__`` would
otherwise import torch for names a torch-free caller (the command line) never uses."""

from __future__ import annotations

import importlib


def lazy_names(package: str, where: dict[str, str], namespace: dict):
    """``(__getattr__, __dir__)`` for ``package``: ``where`` maps each public name to the
    module that defines it; a name is imported on first access and kept in
    ``namespace`` (the package's globals) from then on."""

    def __getattr__(name: str):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(where[name]), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(where))

    return __getattr__, __dir__
