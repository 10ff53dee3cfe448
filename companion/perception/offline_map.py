"""`safer-splat map` and `safer-splat render`: offline mapping of a recording, and a look at a map.

`map` reads a TUM-layout recording (mapping.tum), picks keyframes with the product's selector,
seeds and refines them exactly as the online worker does (mapping.mapper), writes the map as a 3DGS
PLY, and prints quality figures: PSNR on the recording's frames that were not keyframes (held-out
views) after seeding alone and after refinement, and, for a simulator recording whose scene is known,
completeness and floaters against the ground-truth geometry, from the scene's provider
(companion.perception.scenes).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from mapping.camera import Camera, Intrinsics, SensorMount
from mapping.keyframes import KeyframeSelector
from mapping.mapper import Mapper, MapperConfig
from mapping.ply import read_ply, write_ply
from mapping.tum import open_recording

from companion.perception import scenes

HELD_OUT_VIEWS = 8


def _progress(text: str, quiet: bool) -> None:
    if not quiet:
        print(f"\r{text:<78}", end="", file=sys.stderr, flush=True)


def held_out_psnr(mapper: Mapper, views) -> float:
    import torch

    from mapping.losses import psnr

    if not views:
        return math.nan
    with torch.no_grad():
        return float(np.mean([psnr(mapper.refiner.render(v.camera).rgb, v.rgb) for v in views]))


def map_recording(input_dir: str, output: str, iterations: int = 30, final_iterations: int = 200,
                  intrinsics: Intrinsics | None = None, quiet: bool = False) -> dict:
    """Map a recording into `output` (PLY); returns the figures it printed."""
    from mapping.refine import TrainingView

    rec = open_recording(input_dir, intrinsics)
    if len(rec) == 0:
        raise ValueError(f"{input_dir}: no usable frames (RGB with a depth partner inside the pose span)")
    selector = KeyframeSelector()
    keys = [i for i, (t, _, _) in enumerate(rec.frames) if selector.offer(t, *rec.pose_at(t))]
    others = sorted(set(range(len(rec))) - set(keys))
    held = set(others[:: max(1, len(others) // HELD_OUT_VIEWS)][:HELD_OUT_VIEWS])
    mapper = Mapper(MapperConfig())
    seed_only = Mapper(mapper.config)  # the same keyframes seeded without refinement, for the PSNR gain
    held_views, used_kfs = [], []
    t0 = time.perf_counter()
    for i, kf in enumerate(rec.keyframes()):
        if i in held:
            held_views.append(TrainingView.from_keyframe(kf, mapper.config.render_scale))
        if i not in keys:
            continue
        seed_only.add_keyframe(kf)
        mapper.add_keyframe(kf)
        mapper.refine(iterations)
        used_kfs.append(kf)
        _progress(f"map: frame {i + 1}/{len(rec)}, {len(used_kfs)} keyframes, {len(mapper)} Gaussians, "
                  f"{time.perf_counter() - t0:.0f} s", quiet)
    for k in range(0, final_iterations, 20):
        mapper.refine(min(20, final_iterations - k))
        _progress(f"map: final refinement {k + 20}/{final_iterations}, {len(mapper)} Gaussians", quiet)
    if not quiet:
        print(file=sys.stderr)
    g = mapper.gaussians()
    Path(output).resolve().parent.mkdir(parents=True, exist_ok=True)
    write_ply(output, g)
    figures = {"frames": len(rec), "keyframes": len(used_kfs), "gaussians": len(g), "seconds": time.perf_counter() - t0,
               "psnr_held_out_seeded_db": held_out_psnr(seed_only, held_views),
               "psnr_held_out_refined_db": held_out_psnr(mapper, held_views), "held_out_views": len(held_views)}
    scene_name = rec.meta.get("scene")
    if scene_name:
        figures.update(_geometry_figures(scene_name, rec.meta, used_kfs, g))
    print(f"wrote {output}: {figures['gaussians']} Gaussians from {figures['keyframes']} keyframes of "
          f"{figures['frames']} frames in {figures['seconds']:.0f} s")
    print(f"held-out PSNR ({figures['held_out_views']} views): seeded {figures['psnr_held_out_seeded_db']:.2f} dB, "
          f"refined {figures['psnr_held_out_refined_db']:.2f} dB")
    if "completeness" in figures:
        print(f"geometry vs ground truth ({scene_name}): completeness {figures['completeness']:.4f}, "
              f"floaters {figures['floaters']:.4f}")
    return figures


def _geometry_figures(scene_name: str, meta: dict, keyframes, g) -> dict:
    """The scene provider's figures for a map of one of its scenes (companion.perception.scenes); {} if none."""
    provider = scenes.provider_of(scene_name)
    return {} if provider is None else provider.score_map(scene_name, meta, keyframes, g)


def parse_pose(text: str) -> tuple[np.ndarray, np.ndarray]:
    """'x,y,z[,yaw_deg]' (NED m, yaw of the forward camera) or 'x,y,z,qw,qx,qy,qz' (body attitude)."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"pose {text!r}: expected comma-separated numbers") from None
    if len(vals) in (3, 4):
        yaw = math.radians(vals[3]) if len(vals) == 4 else 0.0
        return np.array(vals[:3]), np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    if len(vals) == 7 and np.linalg.norm(vals[3:]) > 0:
        return np.array(vals[:3]), np.array(vals[3:]) / np.linalg.norm(vals[3:])
    raise ValueError(f"pose {text!r}: expected x,y,z[,yaw_deg] or x,y,z,qw,qx,qy,qz")


def render_map(ply: str, pose: str, out: str, width: int = 640, height: int = 480, hfov_deg: float = 90.0,
               depth_out: str | None = None) -> None:
    """Render a PLY map from a forward camera on a body at `pose`; writes an RGB PNG (and a depth PNG)."""
    import cv2
    import torch

    from mapping.gaussians import SH_C0
    from mapping.rasterize import expected_depth, rasterize

    p, q = parse_pose(pose)
    g = read_ply(ply)
    f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    cam = Camera.from_body_pose(SensorMount(Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)), p, q)

    def t(x):
        return torch.tensor(np.asarray(x), dtype=torch.float32)

    with torch.no_grad():
        r = rasterize(t(g.means), t(g.quats_wxyz), t(g.log_scales), t(g.opacity_logits),
                      torch.clamp(0.5 + SH_C0 * t(g.f_dc), 0, 1), cam, t([0.0, 0.0, 0.0]))
    rgb = (r.rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    if not cv2.imwrite(out, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"{out}: could not write the image")
    if depth_out:
        d16 = np.clip(np.round(expected_depth(r).numpy() * 5000.0), 0, 65535).astype(np.uint16)
        cv2.imwrite(depth_out, d16)
    print(f"wrote {out}: {len(g)} Gaussians seen from {p.tolist()} ({r.backend} backend)")
