"""The perception room's settings: the map the daemon starts from and the online mapping worker (config
sections map, mapping)."""

from __future__ import annotations

import re
from typing import Annotated, Literal

from companion.perception import scenes
from companion.service.settings import Bool, Int, OptionalPath, Real, checked, integer, num, section


def _scene(v):
    if not isinstance(v, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", v):
        return None
    known = scenes.scene_names()  # [] without a scene provider: map_source then says none are installed
    if known and v not in known:
        raise ValueError(f"{v!r} is invalid: must be one of " + ", ".join(known))
    return v


@section
class MapConfig:
    """Where the map starts from: a built-in scene, a 3DGS PLY prior map, or empty (built online)."""

    source: Literal["scene", "ply", "none"] = "scene"
    scene: Annotated[str, checked(_scene, "the name of a built-in scene")] = "room"
    ply_path: OptionalPath = None
    confidence_scale: Real = num(1.0, 0.0, 10.0, lo_open=True, unit="factor on the semi-axes")


@section
class MappingConfig:
    """The online mapping worker (mapping.worker), active when a sensor source is configured."""

    enabled: Bool = True
    capacity: Int = integer(1_000_000, 1000, 20_000_000)
    publish_max_hz: Real = num(2.0, 0.0, 50.0, lo_open=True, unit="Hz")
    refine_iterations: Int = integer(3, 0, 10_000)
    refine_keyframe_poses: Bool = False
    torch_threads: Int = integer(1, 1, 64)
    nice: Int = integer(10, 0, 19)
    save_path: OptionalPath = None
