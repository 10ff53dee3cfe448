"""The simulator's scenes as built-in scenes of the daemon (companion.perception.scenes; entry point
`safer_splat.scenes`): their synthetic splat maps, and a recording's map scored against their geometry."""

from __future__ import annotations

from pathlib import Path

SCENE_DIR = Path(__file__).parent / "scenes"


def names() -> list[str]:
    """The scenes of sitl_tests/scenes/, by file name."""
    return sorted(p.stem for p in SCENE_DIR.glob("*.yaml"))


def splat_map(name: str, confidence_scale: float = 1.0):
    """The scene's synthetic splat map as the filter's EllipsoidSet, semi-axes times confidence_scale."""
    from filter import EllipsoidSet

    from .scenes import load_scene
    from .splats import scene_splats

    cloud = scene_splats(load_scene(name))
    return EllipsoidSet(cloud.means, cloud.quats, cloud.scales * confidence_scale, cloud.opacities)


def score_map(name: str, meta: dict, keyframes, gaussians) -> dict:
    """Completeness and floaters of `gaussians` (mapped from `keyframes` of a simulator recording whose
    metadata is `meta`) against the scene's ground truth (sitl_tests.map_quality)."""
    from .map_quality import evaluate, observed_samples
    from .scenes import load_scene
    from .sensors import SensorModel

    scene = load_scene(name)
    samples = observed_samples(scene, SensorModel.from_dict(meta["tof"]), [k.p_ned for k in keyframes],
                               [k.q_body_to_ned_wxyz for k in keyframes])
    q = evaluate(scene, gaussians, samples)
    return {"completeness": q.completeness, "floaters": q.floaters}
