"""Ground-truth images: cameras (``cameras``), splashsurf surfaces and Mitsuba renders
(``pbr``), and whole multi-view videos (``video``: ``generate_video``, ``truth_path``)."""

from liphys.cameras import Intrinsics, camera_rays, hemisphere_rig, look_at, project

__all__ = ["Intrinsics", "camera_rays", "hemisphere_rig", "look_at", "project"]
