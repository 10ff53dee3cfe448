"""The map the daemon starts with: a 3DGS PLY file or a named simulator scene's synthetic splat map."""

from __future__ import annotations

from filter import EllipsoidSet
from mapping.ply import read_ply


def load_map(source: str, scene: str | None = None, ply_path: str | None = None,
             confidence_scale: float = 1.0) -> EllipsoidSet | None:
    """`source` is "scene", "ply" or "none" (no map: the daemon brakes until one arrives).

    Raises ValueError / mapping.ply.PlyError with a clear message for a bad source."""
    if source == "none":
        return None
    if source == "ply":
        if not ply_path:
            raise ValueError("map.source is 'ply' but map.ply_path is not set")
        g = read_ply(ply_path)
        return EllipsoidSet(g.means, g.quats_wxyz, g.semi_axes(confidence_scale), g.opacities())
    if source == "scene":
        from sitl_tests.scenes import load_scene
        from sitl_tests.splats import scene_splats

        cloud = scene_splats(load_scene(scene or "room"))
        return EllipsoidSet(cloud.means, cloud.quats, cloud.scales * confidence_scale, cloud.opacities)
    raise ValueError(f"map.source={source!r} is invalid: must be one of 'scene', 'ply', 'none'")
