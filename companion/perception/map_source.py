"""The map the daemon starts with: a 3DGS PLY file, or a built-in scene's synthetic splat map
(companion.perception.scenes)."""

from __future__ import annotations

from filter import EllipsoidSet
from mapping.ply import read_ply

from companion.perception import scenes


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
        name = scene or "room"
        provider = scenes.provider_of(name)
        if provider is None:
            known = scenes.scene_names()
            raise ValueError(f"map.scene={name!r} is not a built-in scene: " + (
                f"must be one of {', '.join(known)}" if known else "none are installed (the loopback simulator, "
                "sitl_tests, provides them)"))
        return provider.splat_map(name, confidence_scale)
    raise ValueError(f"map.source={source!r} is invalid: must be one of 'scene', 'ply', 'none'")
