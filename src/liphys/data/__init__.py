"""On-disk formats and torch datasets.

Particle datasets: one HDF5 file per split, one group per scene; multi-view videos: a
folder of PNGs with a NeRF/D-NeRF transforms.json (see docs/FORMATS.md).
"""

from liphys.data.dataset import ParticleSequences, ParticleWindows, collate_scenes
from liphys.data.h5 import (
    FORMAT_NAME,
    FORMAT_VERSION,
    ParticleFile,
    SceneRecord,
    assemble_split,
    write_scene_file,
)
from liphys.data.video import VideoFolder, VideoImages

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ParticleFile",
    "ParticleSequences",
    "ParticleWindows",
    "SceneRecord",
    "VideoFolder",
    "VideoImages",
    "assemble_split",
    "collate_scenes",
    "write_scene_file",
]
