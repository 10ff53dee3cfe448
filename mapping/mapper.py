"""The online map: ToF seeding (tier 1) plus photometric refinement (tier 2) over a keyframe buffer.

Every keyframe is seeded at once (`mapping.seeding`), so the filter can see a surface within one
keyframe; refinement (`mapping.refine`) then runs for as many iterations as the worker can afford,
on views drawn from the running buffer, newest first-weighted. The buffer may mix RGB keyframes
and depth-only ones (rgb None: no camera, or no image near the depth frame): those are seeded grey
and trained on the ToF depth term alone (`mapping.refine`), so a drone with a ToF sensor and no
camera still gets its geometry mapped and refined.

Usage (the worker process drives exactly this):
    mapper = Mapper(MapperConfig(), prior=None)
    mapper.add_keyframe(kf)      # -> number of Gaussians seeded
    mapper.refine(20)            # Adam iterations
    g = mapper.gaussians()       # numpy Gaussians, for snapshots and PLY
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from mapping.camera import Keyframe
from mapping.gaussians import Gaussians
from mapping.refine import RefineConfig, Refiner, TrainingView
from mapping.seeding import Seeder, SeedingConfig


@dataclass(frozen=True)
class MapperConfig:
    """seeding / refine: the two tiers' parameters. buffer_keyframes: training views kept (oldest
    dropped). render_scale: training resolution relative to the RGB camera (to the ToF camera for a
    depth-only keyframe). recent_share: fraction of iterations spent on the newest `recent_views`
    views (new surfaces converge first)."""

    seeding: SeedingConfig = field(default_factory=SeedingConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    buffer_keyframes: int = 16
    render_scale: float = 0.5
    recent_share: float = 0.5
    recent_views: int = 3

    def __post_init__(self):
        if not (isinstance(self.buffer_keyframes, int) and self.buffer_keyframes >= 1):
            raise ValueError(f"MapperConfig.buffer_keyframes={self.buffer_keyframes!r} is invalid: must be an int >= 1")
        if not 0 < self.render_scale <= 1:
            raise ValueError(f"MapperConfig.render_scale={self.render_scale!r} is invalid: must be in (0, 1]")
        if not 0 <= self.recent_share <= 1:
            raise ValueError(f"MapperConfig.recent_share={self.recent_share!r} is invalid: must be in [0, 1]")
        if not (isinstance(self.recent_views, int) and self.recent_views >= 1):
            raise ValueError(f"MapperConfig.recent_views={self.recent_views!r} is invalid: must be an int >= 1")


class Mapper:
    """Seeds and refines one map; `prior` (e.g. a loaded PLY or the last snapshot) is its start."""

    def __init__(self, config: MapperConfig | None = None, prior: Gaussians | None = None):
        self.config = config or MapperConfig()
        self.seeder = Seeder(self.config.seeding)
        self.refiner = Refiner(prior if prior is not None else Gaussians.empty(), self.config.refine)
        self.views: deque[TrainingView] = deque(maxlen=self.config.buffer_keyframes)
        self._rng = np.random.default_rng(self.config.refine.seed)
        self.last_seed_s = 0.0
        self.last_losses: list[float] = []

    def add_keyframe(self, kf: Keyframe) -> int:
        """Seed the keyframe's new surfaces and keep it for training; returns Gaussians added."""
        t0 = time.perf_counter()
        result = self.seeder.seed(kf, self.refiner.gaussians())
        self.refiner.append(result.new)
        self.last_seed_s = time.perf_counter() - t0
        self.views.append(TrainingView.from_keyframe(kf, self.config.render_scale))
        return len(result.new)

    def refine(self, iterations: int) -> None:
        """`iterations` Adam steps on views from the buffer."""
        self.last_losses = []
        if not self.views or len(self.refiner) == 0:
            return
        c = self.config
        for _ in range(int(iterations)):
            n = len(self.views)
            if self._rng.random() < c.recent_share:
                i = n - 1 - int(self._rng.integers(min(c.recent_views, n)))
            else:
                i = int(self._rng.integers(n))
            self.last_losses.append(self.refiner.step(self.views[i]))

    def gaussians(self) -> Gaussians:
        return self.refiner.gaussians()

    def __len__(self) -> int:
        return len(self.refiner)
