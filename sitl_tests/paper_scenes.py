"""The five scenes of the paper's simulation study (Section VI, Fig. 3), as synthetic stand-ins.

The paper's splats (Stonehenge, Statues, Flightgate from Splat-Nav, Adirondacks, low-res Flightgate)
are not public, so each scene here is a deterministic ground-truth world of primitives
(``sitl_tests.scenes``: exact signed distances, the collision judge) with a splat map of about the
paper's size. Frames and units: local NED (x north, y east, z down), metres; the ground is z >= 0.

| key | stands in for | ground truth | map |
| --- | --- | --- | --- |
| ``stonehenge`` | Stonehenge (100K) | a ring of standing stones with lintels, an inner horseshoe of trilithons, bluestones, fallen stones | ``scene_splats``, ~100K |
| ``statues`` | Statues (200K) | a sculpture garden: fountain, figures on plinths, lamp posts (thin poles), benches, hedges | ``scene_splats``, ~200K |
| ``flightroom`` | Flightgate (300K) | a 20 m x 14 m x 6 m flight room with a gate panel at its centre, pillars, crates, a tripod pole | ``scene_splats``, ~300K |
| ``adirondacks`` | Adirondacks (500K) | outdoor: trees (trunks and canopies), bushes, boulders and slabs on the ground | ``scene_splats``, ~500K |
| ``flightroom_lowres`` | low-res Flightgate (15K) | the flight room | ~15K large Gaussians merged from the flight room's map (below) |

High-resolution maps are ``sitl_tests.splats.scene_splats`` (flat Gaussians lying on every surface,
covering it without gaps, 1 cm thick) without the surfaces no camera could see (``visible_splats``:
faces resting on the ground or on another primitive, parts inside another primitive). The low-resolution map
imitates the early stage of online mapping (large, sparse Gaussians): each of its Gaussians is the
moment-matched merge (same mean, same covariance: sum of w_i (Sigma_i + mu_i mu_i^T) / sum w_i - mu mu^T,
weights w_i the tangential areas) of the high-resolution Gaussians whose means fall into one cube of
a voxel grid (``LOWRES_VOXEL_M``), semi-axes the square roots of the covariance's eigenvalues (1 sigma,
as for every map here). Unlike the high-resolution maps, these 1-sigma ellipsoids do not cover the
surfaces: between neighbours there are gaps of a decimetre or more, which is what makes the
filter variants differ (points only for ``means``, bounding spheres for ``ball``).

Every scene also states its trajectory circle (centre, radius, vertical undulation): starts and
goals on it are at least ``MIN_START_CLEARANCE_M`` from every obstacle surface (checked by the tests).

Sizes: ``size="paper"`` gives the map sizes above (within ~1%; the low-resolution map has 15.5K),
``size="quick"`` the same worlds with 2x coarser, 3 cm thick high-resolution splats (40K, 62K, 83K, 132K
and 15.5K Gaussians) for the test suite.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scenes import Scene, scene_from_dict
from .splats import SplatCloud, matrices_to_quats_wxyz, scene_splats

SCENE_KEYS: tuple[str, ...] = ("stonehenge", "statues", "flightroom", "adirondacks", "flightroom_lowres")
PAPER_NAMES = {"stonehenge": "Stonehenge", "statues": "Statues", "flightroom": "Flightgate",
               "adirondacks": "Adirondacks", "flightroom_lowres": "low-res Flightgate"}
PAPER_SIZES = {"stonehenge": 100_000, "statues": 200_000, "flightroom": 300_000, "adirondacks": 500_000,
               "flightroom_lowres": 15_000}
SIZES = ("paper", "quick")

#: High-resolution surface spacing (m) per scene at size "paper", chosen for the sizes above.
PAPER_SPACING_M = {"stonehenge": 0.084, "statues": 0.058, "flightroom": 0.080, "adirondacks": 0.055}
QUICK_SPACING_FACTOR = 2.0
#: Thickness (normal semi-axis, m) of the high-resolution splats; it also bounds how finely curved
#: surfaces are tiled (``scene_splats`` keeps the sag under a flat splat below a quarter of it).
NORMAL_SEMI_AXIS_M = {"paper": 0.01, "quick": 0.03}
LOWRES_VOXEL_M = 0.32          # merge cube of the low-resolution map
MIN_START_CLEARANCE_M = 0.6    # starts and goals are at least this far from every surface

FLIGHT_ALTITUDE_M = 1.5        # circle centres fly 1.5 m above the ground (z = -1.5)
UNDULATION_M = 0.3             # start heights vary by +-0.3 m around the circle (10 periods)


@dataclass(frozen=True)
class PaperScene:
    """One scene of the study.

    key: one of SCENE_KEYS. scene: ground truth (exact signed distance). splats: the map the
    filters use. judge: the high-resolution map distances are judged against (``splats`` itself,
    except for the low-resolution scene, where it is the flight room's high-resolution map).
    centre_ned (3,) m, circle_radius_m, undulation_m: the trajectory circle. spacing_m: surface
    spacing of the high-resolution map; lowres_voxel_m: merge cube of a low-resolution map, else None.
    """

    key: str
    scene: Scene
    splats: SplatCloud
    judge: SplatCloud
    centre_ned: np.ndarray
    circle_radius_m: float
    undulation_m: float
    spacing_m: float
    lowres_voxel_m: float | None = None

    @property
    def paper_name(self) -> str:
        return PAPER_NAMES[self.key]


# --------------------------------------------------------------------------------------------
# primitives (scene-dict form, see sitl_tests.scenes)
# --------------------------------------------------------------------------------------------

GROUND = {"type": "ground", "z": 0.0, "colour": [0.42, 0.5, 0.35], "texture": {"kind": "checker", "size_m": 0.5}}
STONE = [0.55, 0.53, 0.5]


def _box(centre, size, yaw_deg=0.0, colour=STONE, quat=None) -> dict:
    d = {"type": "box", "centre": [float(c) for c in centre], "size": [float(s) for s in size], "colour": colour}
    if quat is not None:
        d["quat_wxyz"] = [float(q) for q in quat]
    else:
        d["yaw_deg"] = float(yaw_deg)
    return d


def _cyl(x, y, radius, height, z_bottom=0.0, colour=STONE) -> dict:
    kind = "pole" if radius <= 0.05 else "cylinder"
    return {"type": kind, "centre": [float(x), float(y), float(z_bottom - 0.5 * height)], "radius": float(radius),
            "height": float(height), "colour": colour}


def _sphere(centre, radius, colour=STONE) -> dict:
    return {"type": "sphere", "centre": [float(c) for c in centre], "radius": float(radius), "colour": colour}


def _polar(radius, angle_rad):
    return radius * math.cos(angle_rad), radius * math.sin(angle_rad)


def _tilt_quat(rng: np.random.Generator, max_tilt_deg: float) -> list[float]:
    """A yaw (any) times a tilt (up to max_tilt_deg about a horizontal axis), as w, x, y, z."""
    yaw = rng.uniform(0, 2 * math.pi)
    tilt = math.radians(rng.uniform(0, max_tilt_deg))
    axis_angle = rng.uniform(0, 2 * math.pi)
    qy = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qt = np.array([math.cos(tilt / 2), math.sin(tilt / 2) * math.cos(axis_angle),
                   math.sin(tilt / 2) * math.sin(axis_angle), 0.0])
    w1, x1, y1, z1 = qt
    w2, x2, y2, z2 = qy
    q = np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    return (q / np.linalg.norm(q)).tolist()


def stonehenge_primitives() -> list[dict]:
    """A ring of 14 sarsen uprights (3 fallen) on r = 4.6 m with lintels, three trilithons on
    r = 2.4 m, six bluestone pillars on r = 1.5 m, an altar stone, four station stones on r = 9.2 m."""
    rng = np.random.default_rng(11)
    prims = [GROUND]
    fallen = {3, 8, 11}
    n = 14
    for k in range(n):
        th = 2 * math.pi * k / n + rng.uniform(-0.03, 0.03)
        x, y = _polar(4.6, th)
        if k in fallen:  # lying on the ground, pushed outwards, below flight height
            x, y = _polar(5.0, th)
            prims.append(_box([x, y, -0.35], [3.0, 1.0, 0.7], math.degrees(th) + 70 + rng.uniform(-10, 10)))
            continue
        prims.append(_box([x, y, -1.6], [0.8, 1.0, 3.2], math.degrees(th) + rng.uniform(-4, 4)))
        if k % 2 == 0 and (k + 1) not in fallen:
            mid = th + math.pi / n
            x, y = _polar(4.6, mid)
            prims.append(_box([x, y, -3.45], [0.8, 2.0 * 4.6 * math.sin(math.pi / n) + 0.8, 0.5], math.degrees(mid)))
    for ang in (-70.0, 0.0, 70.0):  # the horseshoe, open to the south
        th = math.radians(ang)
        for side in (-1.0, 1.0):
            x, y = _polar(2.4, th + side * 0.27)
            prims.append(_box([x, y, -2.0], [0.7, 0.9, 4.0], ang))
        x, y = _polar(2.4, th)
        prims.append(_box([x, y, -4.3], [0.7, 2.4, 0.6], ang))
    for k in range(6):  # bluestones: slender pillars
        th = -150 + 60 * k + 15
        x, y = _polar(1.5, math.radians(th))
        h = 2.0 + 0.2 * (k % 3)
        prims.append(_box([x, y, -0.5 * h], [0.35, 0.5, h], th + 20 * (k % 2), [0.45, 0.48, 0.55]))
    prims.append(_box([0.2, 0.0, -0.25], [1.6, 0.6, 0.5], 10.0))  # altar stone
    for k in range(4):
        x, y = _polar(9.2, math.radians(45 + 90 * k))
        prims.append(_box([x, y, -0.6], [0.6, 0.6, 1.2], 45 + 90 * k))
    return prims


def statues_primitives() -> list[dict]:
    """A fountain basin at the centre with a sphere on a column, eight figures on plinths on
    r = 3.4 m, six lamp posts (4 cm poles) on r = 5.2 m, four benches, a square of hedges at 8.5 m."""
    rng = np.random.default_rng(12)
    marble, bronze = [0.85, 0.84, 0.8], [0.55, 0.4, 0.2]
    prims = [GROUND,
             _box([0.0, 0.0, -0.25], [2.2, 2.2, 0.5], 45.0, marble),  # the basin
             _cyl(0.7, -0.5, 0.15, 1.2, colour=marble),  # off-centre, so that not every path meets it head-on
             _sphere([0.7, -0.5, -1.5], 0.45, marble)]
    for k in range(8):
        th = math.radians(22.5 + 45 * k)
        x, y = _polar(3.4, th)
        prims.append(_box([x, y, -0.5], [0.8, 0.8, 1.0], math.degrees(th), marble))
        kind = k % 3
        if kind == 0:  # a standing figure with outstretched arms
            prims.append(_cyl(x, y, 0.22, 0.9, z_bottom=-1.0, colour=bronze))
            prims.append(_box([x, y, -1.9], [0.5, 0.5, 0.12], math.degrees(th), bronze))  # shoulders
            prims.append(_sphere([x, y, -2.1], 0.16, bronze))
            for side in (-1.0, 1.0):
                ax, ay = _polar(0.42, th + side * math.pi / 2)
                prims.append(_box([x + ax, y + ay, -1.75], [0.12, 0.5, 0.12],
                                  math.degrees(th) + rng.uniform(-20, 20), bronze))
        elif kind == 1:  # an abstract tilted slab
            prims.append(_box([x, y, -1.7], [0.25, 0.7, 1.3], colour=bronze, quat=_tilt_quat(rng, 20)))
        else:  # a sphere on a column
            prims.append(_box([x, y, -1.4], [0.24, 0.24, 0.8], math.degrees(th), marble))
            prims.append(_sphere([x, y, -2.2], 0.4, bronze))
    for k in range(6):
        x, y = _polar(5.2, math.radians(60 * k + 17))
        prims.append(_cyl(x, y, 0.04, 3.2, colour=[0.15, 0.15, 0.15]))
        prims.append(_sphere([x, y, -3.35], 0.18, [0.95, 0.95, 0.8]))
    for k in range(4):
        th = math.radians(45 + 90 * k)
        x, y = _polar(5.6, th)
        prims.append(_box([x, y, -0.225], [0.5, 1.6, 0.45], math.degrees(th), [0.5, 0.35, 0.2]))
    green = [0.2, 0.45, 0.2]
    for sx, sy, along in ((8.5, 0, 1), (-8.5, 0, 1), (0, 8.5, 0), (0, -8.5, 0)):
        size = [0.6, 17.6, 1.5] if along else [17.6, 0.6, 1.5]
        prims.append(_box([sx, sy, -0.75], size, 0.0, green))
    return prims


def flightroom_primitives() -> list[dict]:
    """A 20 m x 14 m x 6 m room (walls, ceiling, floor) with a 6 m x 3 m gate panel across x = 0
    and a 1.5 m x 1.5 m opening centred at 1.5 m height; two pillars, crates, a tripod pole."""
    wall, grey = [0.8, 0.8, 0.78], [0.6, 0.6, 0.65]
    prims = [GROUND,
             _box([10.1, 0.0, -3.0], [0.2, 14.4, 6.0], colour=wall),
             _box([-10.1, 0.0, -3.0], [0.2, 14.4, 6.0], colour=wall),
             _box([0.0, 7.1, -3.0], [20.0, 0.2, 6.0], colour=wall),
             _box([0.0, -7.1, -3.0], [20.0, 0.2, 6.0], colour=wall),
             _box([0.0, 0.0, -6.1], [20.4, 14.4, 0.2], colour=wall),
             {"type": "wall", "centre": [0.0, 0.0, -1.5], "width": 6.0, "height": 3.0, "thickness": 0.15,
              "yaw_deg": 0.0, "holes": [{"centre": [0.0, 0.0], "size": [1.5, 1.5]}], "colour": [0.9, 0.5, 0.1],
              "texture": {"kind": "stripes", "size_m": 0.3}},
             _cyl(2.6, 1.3, 0.3, 6.0, colour=grey),
             _cyl(-2.3, -1.9, 0.3, 6.0, colour=grey),
             _box([1.6, -2.6, -0.5], [1.0, 1.0, 1.0], 15.0, [0.6, 0.45, 0.3]),
             _box([1.7, -2.5, -1.4], [0.8, 0.8, 0.8], 40.0, [0.6, 0.45, 0.3]),
             _box([-1.8, 2.6, -0.6], [1.2, 0.8, 1.2], -20.0, [0.6, 0.45, 0.3]),
             _cyl(-1.4, 1.2, 0.03, 2.2, colour=[0.1, 0.1, 0.1]),
             _sphere([-1.4, 1.2, -2.25], 0.08, [0.1, 0.1, 0.1])]  # a camera on a pole
    return prims


def adirondacks_primitives() -> list[dict]:
    """Trees (trunks r 0.12-0.3 m, canopies above 2.6 m), bushes and boulders that reach flight
    height, slabs; random but fixed (seed 13), none in the band 7-9 m from the centre."""
    rng = np.random.default_rng(13)
    bark, leaf, rock = [0.4, 0.3, 0.2], [0.2, 0.45, 0.18], [0.5, 0.5, 0.48]
    prims = [GROUND, _sphere([0.4, -0.3, -0.5], 1.5, rock)]  # a glacial erratic at the centre
    placed: list[tuple[float, float, float]] = [(0.4, -0.3, 1.5)]

    def free(x, y, r):
        d = math.hypot(x, y)
        if 7.0 - r < d < 9.0 + r or d > 13.0 - r:
            return False
        return all(math.hypot(x - px, y - py) > r + pr + 0.7 for px, py, pr in placed)

    def place(r):
        for _ in range(1000):
            x, y = rng.uniform(-13, 13, size=2)
            if free(x, y, r):
                placed.append((x, y, r))
                return x, y
        raise RuntimeError("adirondacks: no room left")  # pragma: no cover - fixed seed

    for _ in range(26):
        r, h = round(float(rng.uniform(0.12, 0.3)), 2), rng.uniform(4.5, 7.0)
        x, y = place(r)
        prims.append(_cyl(x, y, r, h, colour=bark))
        for j in range(int(rng.integers(1, 3))):
            cr = rng.uniform(0.9, 1.5)
            dx, dy = rng.uniform(-0.25, 0.25, size=2)
            prims.append(_sphere([x + dx, y + dy, -(h - 0.3 * cr - 0.6 * cr * j)], cr, leaf))
    for _ in range(12):  # bushes: tops 1.0-1.5 m, inside the lower flight band
        r = rng.uniform(0.6, 0.9)
        x, y = place(r)
        prims.append(_sphere([x, y, -rng.uniform(0.4, 0.6)], r, leaf))
    for _ in range(14):  # boulders, some reaching flight height
        r = rng.uniform(0.5, 1.05)
        x, y = place(r)
        prims.append(_sphere([x, y, -rng.uniform(-0.2, 0.4) * r], r, rock))
    for _ in range(8):  # slabs
        size = rng.uniform([0.7, 0.5, 0.5], [1.6, 1.1, 2.2])
        x, y = place(0.5 * float(np.hypot(size[0], size[1])))
        prims.append(_box([x, y, -0.35 * size[2]], size, colour=rock, quat=_tilt_quat(rng, 25)))
    return prims


_WORLDS = {
    "stonehenge": (stonehenge_primitives, 6.7),
    "statues": (statues_primitives, 6.6),
    "flightroom": (flightroom_primitives, 4.5),
    "adirondacks": (adirondacks_primitives, 8.0),
}


def ground_truth(key: str) -> tuple[Scene, float]:
    """The ground-truth scene of `key` (the low-res scene shares the flight room's) and its circle radius m."""
    world = "flightroom" if key == "flightroom_lowres" else key
    if world not in _WORLDS:
        raise ValueError(f"unknown paper scene {key!r} (known: {', '.join(SCENE_KEYS)})")
    make, radius = _WORLDS[world]
    spawn = [radius, 0.0, -FLIGHT_ALTITUDE_M]
    return scene_from_dict({"name": world, "spawn": spawn, "primitives": make()}, source=f"paper scene {world}"), radius


# --------------------------------------------------------------------------------------------
# maps
# --------------------------------------------------------------------------------------------

def merge_to_voxels(cloud: SplatCloud, voxel_m: float) -> SplatCloud:
    """Moment-matched merge of the Gaussians whose means share a cube of edge voxel_m (module docstring).

    Weights are the tangential areas s1 s2 of the (flat) Gaussians; the merged semi-axes are the
    square roots of the eigenvalues of the merged covariance (1 sigma), floored at 1 mm.
    """
    keys = np.floor(cloud.means / voxel_m).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.reshape(-1)
    n = int(group.max()) + 1
    w = cloud.scales[:, 0] * cloud.scales[:, 1]
    W = np.bincount(group, w, minlength=n)
    R = cloud.rotations()
    cov_i = np.einsum("kij,kj,klj->kil", R, cloud.scales ** 2, R)
    second = cov_i + np.einsum("ki,kj->kij", cloud.means, cloud.means)
    mean = np.stack([np.bincount(group, w * cloud.means[:, a], minlength=n) for a in range(3)], axis=1) / W[:, None]
    m2 = np.empty((n, 3, 3))
    for a in range(3):
        for b in range(3):
            m2[:, a, b] = np.bincount(group, w * second[:, a, b], minlength=n)
    cov = m2 / W[:, None, None] - np.einsum("ki,kj->kij", mean, mean)
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    evals, evecs = np.linalg.eigh(cov)
    evecs[np.linalg.det(evecs) < 0, :, 0] *= -1.0  # proper rotations
    colours = np.stack([np.bincount(group, w * cloud.colours[:, a], minlength=n) for a in range(3)], axis=1) / W[:, None]
    return SplatCloud(means=mean, quats=matrices_to_quats_wxyz(evecs), scales=np.sqrt(np.maximum(evals, 1e-6)),
                      opacities=np.ones(n), colours=np.clip(colours, 0.0, 1.0))


def visible_splats(scene: Scene, cloud: SplatCloud, tol_m: float = 1e-6) -> SplatCloud:
    """The Gaussians a camera could have seen: those whose mean lies on or inside no primitive but its own.

    Drops faces resting on the ground or on another primitive (a stone's base, a pillar's ends in the
    floor and ceiling, a trunk's top inside its canopy) and the parts of overlapping primitives inside
    each other, which a reconstruction from images never contains. The union's visible surface stays
    covered, except for slivers of at most one splat along concave contact lines (a stone meeting the
    ground), which a robot sphere cannot reach.
    """
    on_or_inside = np.zeros(len(cloud), dtype=np.int64)
    for prim in scene.primitives:
        on_or_inside += prim.signed_distance(cloud.means) <= tol_m
    return cloud.subset(np.flatnonzero(on_or_inside <= 1))


def build_scene(key: str, size: str = "paper") -> PaperScene:
    """Scene `key` at size "paper" or "quick" (module docstring); deterministic."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {SIZES}, got {size!r}")
    scene, radius = ground_truth(key)
    world = scene.name
    spacing = PAPER_SPACING_M[world] * (QUICK_SPACING_FACTOR if size == "quick" else 1.0)
    high = visible_splats(scene, scene_splats(scene, spacing_m=spacing, normal_semi_axis_m=NORMAL_SEMI_AXIS_M[size],
                                              seed=0))
    centre = np.array([0.0, 0.0, -FLIGHT_ALTITUDE_M])
    if key == "flightroom_lowres":
        low = merge_to_voxels(high, LOWRES_VOXEL_M)
        return PaperScene(key, scene, low, high, centre, radius, UNDULATION_M, spacing, LOWRES_VOXEL_M)
    return PaperScene(key, scene, high, high, centre, radius, UNDULATION_M, spacing)


def build_scenes(keys=SCENE_KEYS, size: str = "paper") -> dict[str, PaperScene]:
    """The scenes of `keys`; the low-resolution flight room shares the flight room's map when both are asked."""
    out: dict[str, PaperScene] = {}
    for key in keys:
        if key == "flightroom_lowres" and "flightroom" in out:
            hi = out["flightroom"]
            out[key] = PaperScene(key, hi.scene, merge_to_voxels(hi.splats, LOWRES_VOXEL_M), hi.splats,
                                  hi.centre_ned, hi.circle_radius_m, hi.undulation_m, hi.spacing_m, LOWRES_VOXEL_M)
        else:
            out[key] = build_scene(key, size)
    return out
