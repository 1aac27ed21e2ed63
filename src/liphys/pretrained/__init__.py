"""Shipped simulators, loadable by name wherever a run folder is accepted.

This folder holds the shipped files and their registry ``models.json``; the code that
reads and writes them is ``liphys.store.registry`` (and ``liphys.store.loading``, which
builds the models), re-exported here.

``models.json`` beside this file is the registry: each name gives a file in this
package, its sha256 (checked on every load, so a damaged or swapped file is refused),
the model's kind and particle radius, and how it was made (the training command, the
dataset's fingerprint, iterations, wall time and its Table 2 row).

Two formats:

* ``dlf``: DeepLagrangianFluids' published PyTorch weights, vendored unchanged under
  their licence (``dlf/README.md``). Their parameter names map one to one onto
  ``CConvNet``: ``conv0_obstacle`` -> ``conv0_box``, ``dense0_fluid`` -> ``dense0``,
  ``convN``/``denseN`` -> ``convs.N-1``/``denses.N-1``, ``kernel`` -> ``weight``; the
  ``offset`` tensors are zero and dropped. ``dlf`` is the published model at its own
  radius (r = 0.025 m); ``dlf-r0.05`` is the same network at r = 0.05 m (every distance
  doubles: the neighbourhood is 0.225 m), the starting point of the ``small`` models.
* ``liphys``: a Stage A checkpoint stripped to the model and its metadata.
"""

from liphys.store.loading import load_shipped
from liphys.store.registry import (
    DLF_CHANNELS,
    MODELS_BEGIN,
    MODELS_END,
    ShippedModel,
    alias,
    alias_target,
    annotate,
    dataset_fingerprint,
    dlf_state_dict,
    dlf_weights_path,
    get_shipped,
    is_shipped_name,
    models_markdown,
    package_dir,
    renderer_path,
    sha256_of,
    ship,
    ship_renderer,
    shipped_models,
    table2_row,
    training_seconds,
    verified_path,
)

__all__ = [
    "DLF_CHANNELS",
    "MODELS_BEGIN",
    "MODELS_END",
    "ShippedModel",
    "alias",
    "alias_target",
    "annotate",
    "dataset_fingerprint",
    "dlf_state_dict",
    "dlf_weights_path",
    "get_shipped",
    "is_shipped_name",
    "load_shipped",
    "models_markdown",
    "package_dir",
    "renderer_path",
    "sha256_of",
    "ship",
    "ship_renderer",
    "shipped_models",
    "table2_row",
    "training_seconds",
    "verified_path",
]
