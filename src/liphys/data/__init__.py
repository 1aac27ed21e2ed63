"""On-disk formats and torch datasets.

Particle datasets: one HDF5 file per split, one group per scene; multi-view videos: a
folder of PNGs with a NeRF/D-NeRF transforms.json (see docs/FORMATS.md). The names below
load on first use (``liphys.lazy``): the solver's side (``generate particles`` and its
workers) reads and writes files without loading torch.
"""

from liphys.lazy import lazy_names

_WHERE = {
    "ParticleSequences": "liphys.data.dataset",
    "ParticleWindows": "liphys.data.dataset",
    "collate_scenes": "liphys.data.dataset",
    "FORMAT_NAME": "liphys.data.h5",
    "FORMAT_VERSION": "liphys.data.h5",
    "ParticleFile": "liphys.data.h5",
    "SceneRecord": "liphys.data.h5",
    "assemble_split": "liphys.data.h5",
    "write_scene_file": "liphys.data.h5",
    "VideoFolder": "liphys.data.video",
    "VideoImages": "liphys.data.video",
}

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_names(__name__, _WHERE, globals())
