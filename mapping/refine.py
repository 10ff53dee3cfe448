"""Photometric refinement of the map, tier 2 (3DGS, Kerbl et al. 2023, Sec. 5; SplatBridge's online use).

Adam on means, log-scales, quaternions, logit-opacities and degree-0 colour coefficients, against
the loss of `mapping.losses` (L1 + 0.2 D-SSIM on RGB plus a ToF depth term), over a running buffer
of training views. A view made from a depth-only keyframe (no camera image) is trained on the depth
term only, and its step leaves the colours alone (not even Adam's momentum moves them): it says
nothing about colour. Every `densify_every` iterations the adaptive density control of 3DGS runs:

- grow: Gaussians whose mean screen-space gradient (averaged over the views they were seen in, in
  gsplat's normalised units: d loss / d pixel times half the image width) exceeds `grow_grad2d` are
  cloned when small (largest semi-axis <= `grow_scale_m`) or split
  in two when large (samples from the Gaussian, semi-axes / 1.6);
- prune: Gaussians with opacity below `prune_opacity` or a semi-axis above `prune_scale_m`.

The screen-space gradient is the gradient w.r.t. the 3D mean across the view, scaled to pixels by
z / f (a 1 px shift of the projected mean moves the mean by z / f metres across the view): the
quantity 3DGS thresholds, obtained without a hook inside the rasterizer.

With `refine_poses`, each view's camera pose is refined too (`mapping.view_pose`: a rigid correction
per view, clamped near the odometry pose and pulled back towards it by `pose_prior`), as SplatBridge
refines its keyframe poses. Off by default: it needs tens of iterations per view to help (room
survey, poses 2 cm / 1 deg off, 600 iterations over 12 views: held-out PSNR 22.3 -> 23.7 dB, mean
pose error 2.8 -> 2.2 cm and 1.3 -> 0.9 deg; at 150 iterations no gain), and the filter flies in the
odometry frame whatever the map's views settle on.

Usage:
    refiner = Refiner(gaussians, RefineConfig())
    view = TrainingView.from_keyframe(keyframe, render_scale=0.5)
    for _ in range(100):
        refiner.step(view)
    g = refiner.gaussians()
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from mapping.camera import Camera, Keyframe
from mapping.gaussians import SH_C0, Gaussians
from mapping.losses import view_loss
from mapping.rasterize import rasterize
from mapping.view_pose import PoseCorrection, quat_to_matrix

PARAMS = ("means", "log_scales", "quats_wxyz", "opacity_logits", "f_dc")


@dataclass(frozen=True)
class RefineConfig:
    """Refinement parameters (SI units; learning rates per parameter group, Adam).

    lr_means_m: step size of the means (m per step at unit normalised gradient).
    lr_log_scales, lr_quats, lr_opacity, lr_colour: 3DGS's defaults for the other groups.
    ssim_weight: lambda of the D-SSIM term (3DGS: 0.2).
    depth_weight: weight of the ToF depth L1 (per metre).
    densify_every: iterations between density-control passes (0 disables them).
    grow_grad2d: mean screen-space gradient norm (gsplat's units; gsplat uses 2e-4 over tens of
        thousands of iterations, online refinement runs far fewer, so growth is held back) above which a
        Gaussian grows.
    grow_scale_m: clone below / split above this largest semi-axis.
    prune_opacity: Gaussians below this opacity are removed.
    prune_scale_m: Gaussians with a semi-axis above this are removed.
    max_gaussians: growth stops at this many Gaussians.
    refine_poses: also refine each training view's camera pose (`mapping.view_pose`).
    lr_pose: step size of the pose corrections (m, and rad for small angles, per step).
    max_pose_correction_m, max_pose_correction_rad: the most a pose correction may move a view's
        camera (translation, rotation about its optical centre).
    pose_prior: weight of the pull of each correction back to the odometry pose, added to the view's
        loss as pose_prior ((|t| / max_m)^2 + (angle / max_rad)^2) (0: none; the clamp still holds).
    background: RGB composited behind the map.
    backend: rasterizer backend ("auto", "cpu", "gsplat").
    seed: random seed for splits and view sampling.
    """

    lr_means_m: float = 2e-4
    lr_log_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacity: float = 5e-2
    lr_colour: float = 2.5e-3
    ssim_weight: float = 0.2
    depth_weight: float = 0.5
    densify_every: int = 200
    grow_grad2d: float = 1e-3
    grow_scale_m: float = 0.05
    prune_opacity: float = 0.005
    prune_scale_m: float = 0.5
    max_gaussians: int = 500_000
    refine_poses: bool = False
    lr_pose: float = 2e-3
    max_pose_correction_m: float = 0.05
    max_pose_correction_rad: float = math.radians(2.0)
    pose_prior: float = 0.02
    background: tuple[float, float, float] = (0.5, 0.5, 0.5)
    backend: str = "auto"
    seed: int = 0

    def __post_init__(self):
        for name in ("lr_means_m", "lr_log_scales", "lr_quats", "lr_opacity", "lr_colour", "grow_grad2d",
                     "grow_scale_m", "prune_scale_m", "lr_pose", "max_pose_correction_m",
                     "max_pose_correction_rad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RefineConfig.{name}={v!r} is invalid: must be a finite number > 0")
        if not (isinstance(self.pose_prior, (int, float)) and math.isfinite(self.pose_prior) and self.pose_prior >= 0):
            raise ValueError(f"RefineConfig.pose_prior={self.pose_prior!r} is invalid: must be a finite number >= 0")
        for name in ("ssim_weight", "prune_opacity"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v < 1):
                raise ValueError(f"RefineConfig.{name}={v!r} is invalid: must be in [0, 1)")
        if not (isinstance(self.depth_weight, (int, float)) and self.depth_weight >= 0):
            raise ValueError(f"RefineConfig.depth_weight={self.depth_weight!r} is invalid: must be >= 0")
        for name in ("densify_every", "max_gaussians"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 0):
                raise ValueError(f"RefineConfig.{name}={v!r} is invalid: must be an int >= 0")
        if not isinstance(self.refine_poses, bool):
            raise ValueError(f"RefineConfig.refine_poses={self.refine_poses!r} is invalid: must be true or false")


@dataclass(frozen=True)
class TrainingView:
    """One keyframe prepared for training: the RGB camera at render resolution, the target image
    (H,W,3) in [0,1], and the ToF depth reprojected into that camera (H,W) m, 0 where unknown
    (nearest ToF point per pixel). A depth-only keyframe gives the ToF camera at render resolution
    and rgb None (trained on the depth term only). `pose`: the view's pose correction, trained
    when the refiner refines poses; `pose.corrected_camera(camera)` is the camera it describes.
    The depth target moves with it: RGB and ToF cameras are rigid on the body."""

    camera: Camera
    rgb: torch.Tensor | None
    depth_m: torch.Tensor
    t_s: float
    pose: PoseCorrection = field(default_factory=PoseCorrection)

    @property
    def has_rgb(self) -> bool:
        return self.rgb is not None

    @classmethod
    def from_keyframe(cls, kf: Keyframe, render_scale: float = 0.5) -> "TrainingView":
        import cv2

        cam = kf.rgb_camera if kf.rgb is not None else kf.depth_camera
        k = cam.intrinsics.scaled(render_scale)
        cam = Camera(k, cam.R_world_to_cam, cam.t_world_to_cam)
        rgb = None
        if kf.rgb is not None:
            small = cv2.resize(np.asarray(kf.rgb), (k.width, k.height), interpolation=cv2.INTER_AREA)
            rgb = torch.from_numpy(small.astype(np.float32) / 255.0)
        depth = np.zeros((k.height, k.width))
        points, _ = kf.depth_camera.backproject(kf.depth_m)
        if points.shape[0]:
            x = cam.world_to_cam(points)
            z = x[:, 2]
            ok = z > 1e-3
            u = np.rint(k.fx * x[ok, 0] / z[ok] + k.cx).astype(np.int64)
            v = np.rint(k.fy * x[ok, 1] / z[ok] + k.cy).astype(np.int64)
            z = z[ok]
            inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
            u, v, z = u[inside], v[inside], z[inside]
            order = np.argsort(-z)  # nearest written last wins
            depth[v[order], u[order]] = z[order]
        return cls(cam, rgb, torch.from_numpy(depth.astype(np.float32)), float(kf.t_s))


class Refiner:
    """The trainable map: parameters, their Adam state, density-control statistics."""

    def __init__(self, gaussians: Gaussians, config: RefineConfig | None = None):
        self.config = config or RefineConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self.iterations = 0
        self._set_params({name: torch.tensor(np.asarray(getattr(gaussians, name)), dtype=torch.float32)
                          for name in PARAMS}, None)

    # --- parameters and optimiser state -------------------------------------------------------
    def _set_params(self, values: dict[str, torch.Tensor], state: dict | None):
        """Install parameter tensors; `state` maps name -> (exp_avg, exp_avg_sq, step) rows or None."""
        c = self.config
        self.params = {n: torch.nn.Parameter(values[n].contiguous()) for n in PARAMS}
        lrs = {"means": c.lr_means_m, "log_scales": c.lr_log_scales, "quats_wxyz": c.lr_quats,
               "opacity_logits": c.lr_opacity, "f_dc": c.lr_colour}
        self.optimizer = torch.optim.Adam([{"params": [self.params[n]], "lr": lrs[n], "name": n} for n in PARAMS],
                                          eps=1e-15)
        if state:
            for n in PARAMS:
                avg, avg_sq, step = state[n]
                self.optimizer.state[self.params[n]] = {"step": step, "exp_avg": avg.contiguous(),
                                                        "exp_avg_sq": avg_sq.contiguous()}
        k = self.params["means"].shape[0]
        self._grad2d = torch.zeros(k)
        self._seen = torch.zeros(k)

    def _state_rows(self) -> dict:
        out = {}
        for n in PARAMS:
            p = self.params[n]
            st = self.optimizer.state.get(p)
            if st:
                out[n] = (st["exp_avg"], st["exp_avg_sq"], st["step"])
            else:
                out[n] = (torch.zeros_like(p), torch.zeros_like(p), torch.tensor(0.0))
        return out

    def _rebuild(self, keep: torch.Tensor, extra: dict[str, torch.Tensor] | None = None):
        """Keep rows `keep` (bool mask) and append `extra` rows (fresh Adam state)."""
        state = self._state_rows()
        values, new_state = {}, {}
        for n in PARAMS:
            p = self.params[n].detach()[keep]
            avg, avg_sq, step = state[n]
            avg, avg_sq = avg[keep], avg_sq[keep]
            if extra is not None:
                e = extra[n].to(p.dtype)
                p = torch.cat([p, e])
                avg = torch.cat([avg, torch.zeros_like(e)])
                avg_sq = torch.cat([avg_sq, torch.zeros_like(e)])
            values[n], new_state[n] = p, (avg, avg_sq, step)
        grad_px, seen = self._grad2d[keep], self._seen[keep]
        self._set_params(values, new_state)
        n_extra = self.params["means"].shape[0] - grad_px.shape[0]
        self._grad2d = torch.cat([grad_px, torch.zeros(n_extra)])
        self._seen = torch.cat([seen, torch.zeros(n_extra)])

    def __len__(self) -> int:
        return self.params["means"].shape[0]

    def append(self, g: Gaussians) -> None:
        """Add new Gaussians (e.g. freshly seeded) with fresh optimiser state."""
        if len(g):
            self._rebuild(torch.ones(len(self), dtype=torch.bool),
                          {n: torch.tensor(np.asarray(getattr(g, n)), dtype=torch.float32) for n in PARAMS})

    def gaussians(self) -> Gaussians:
        """The current parameters as a numpy `Gaussians` (float64 copies; no higher SH)."""
        p = {n: self.params[n].detach().numpy().astype(np.float64) for n in PARAMS}
        return Gaussians(p["means"], p["log_scales"], p["quats_wxyz"], p["opacity_logits"], p["f_dc"],
                         np.zeros((len(self), 0)))

    # --- training -------------------------------------------------------------------------------
    def render(self, camera: Camera, pose: PoseCorrection | None = None):
        """The map seen by `camera`, or by the camera `pose` corrects (differentiable in both)."""
        p = self.params
        means, quats = p["means"], p["quats_wxyz"]
        if pose is not None:
            means, quats = pose.move_map(means, quats, camera.centre_ned)
        colours = torch.clamp(0.5 + SH_C0 * p["f_dc"], 0.0, 1.0)
        return rasterize(means, quats, p["log_scales"], p["opacity_logits"], colours, camera,
                         torch.tensor(self.config.background, dtype=torch.float32), self.config.backend)

    def loss(self, view: TrainingView) -> torch.Tensor:
        """`mapping.losses.view_loss` of the current map in the view (depth term only without rgb),
        through the view's corrected camera when poses are refined."""
        c = self.config
        r = self.render(view.camera, view.pose if c.refine_poses else None)
        loss = view_loss(r.rgb, r.depth, r.alpha, view.rgb, view.depth_m, c.ssim_weight, c.depth_weight)
        if c.refine_poses and c.pose_prior > 0:
            loss = loss + c.pose_prior * view.pose.size2(c.max_pose_correction_m, c.max_pose_correction_rad)
        return loss

    def step(self, view: TrainingView) -> float:
        """One Adam iteration on one view; density control when due. Returns the loss. A depth-only
        view leaves the colours out of the step; with depth_weight 0 it has nothing to teach and is
        skipped (0.0)."""
        if len(self) == 0 or (view.rgb is None and self.config.depth_weight == 0):
            return 0.0
        self.optimizer.zero_grad(set_to_none=True)
        view.pose.zero_grad()
        loss = self.loss(view)
        loss.backward()
        if view.rgb is None:
            # Its colour gradient is exactly zero; without a gradient Adam skips the colours, where a
            # zero one would still move them by their momentum from the RGB views.
            self.params["f_dc"].grad = None
        self._accumulate_screen_gradients(view.camera)
        self.optimizer.step()
        c = self.config
        if c.refine_poses:
            view.pose.step(c.lr_pose, c.max_pose_correction_m, c.max_pose_correction_rad)
        self.iterations += 1
        if c.densify_every and self.iterations % c.densify_every == 0:
            self.densify_and_prune()
        return float(loss.detach())

    def _accumulate_screen_gradients(self, camera: Camera):
        g = self.params["means"].grad
        if g is None:
            return
        with torch.no_grad():
            R = torch.tensor(camera.R_world_to_cam, dtype=torch.float32)
            t = torch.tensor(camera.t_world_to_cam, dtype=torch.float32)
            z = self.params["means"] @ R[2] + t[2]
            g_cam = g @ R.T  # gradient in camera axes; lateral components move the projection
            lateral = torch.sqrt(g_cam[:, 0] ** 2 + g_cam[:, 1] ** 2)
            seen = (g.abs().sum(1) > 0) & (z > 0)
            half_width = 0.5 * camera.intrinsics.width
            self._grad2d += torch.where(seen, lateral * z / camera.intrinsics.fx * half_width, 0.0)
            self._seen += seen.float()

    def densify_and_prune(self) -> dict:
        """The 3DGS density control (module docstring); returns counts of cloned, split and pruned."""
        c = self.config
        with torch.no_grad():
            p = self.params
            scales = torch.exp(p["log_scales"])
            big = scales.max(1).values
            mean_grad = self._grad2d / self._seen.clamp(min=1)
            grow = (mean_grad > c.grow_grad2d) & (self._seen > 0)
            room = max(0, c.max_gaussians - len(self))
            idx = torch.nonzero(grow).flatten()
            if idx.numel() > room:
                idx = idx[torch.argsort(mean_grad[idx], descending=True)[:room]]
            clone = idx[big[idx] <= c.grow_scale_m]
            split = idx[big[idx] > c.grow_scale_m]
            opacity = torch.sigmoid(p["opacity_logits"])
            prune = (opacity < c.prune_opacity) | (big > c.prune_scale_m)
            prune[split] = True  # a split Gaussian is replaced by its two samples
            extra = {n: p[n].detach()[clone] for n in PARAMS}
            if split.numel():
                q = p["quats_wxyz"][split]
                rot = quat_to_matrix(q / q.norm(dim=1, keepdim=True))
                samples = []
                for _ in range(2):
                    noise = torch.from_numpy(self._rng.normal(size=(split.numel(), 3))).float()
                    samples.append(p["means"][split] + torch.einsum("kij,kj->ki", rot, noise * scales[split]))
                extra["means"] = torch.cat([extra["means"], *samples])
                extra["log_scales"] = torch.cat([extra["log_scales"]] + [p["log_scales"][split] - math.log(1.6)] * 2)
                for n in ("quats_wxyz", "opacity_logits", "f_dc"):
                    extra[n] = torch.cat([extra[n]] + [p[n].detach()[split]] * 2)
            self._rebuild(~prune, extra)
            self._grad2d.zero_()
            self._seen.zero_()
        return {"cloned": int(clone.numel()), "split": int(split.numel()), "pruned": int(prune.sum())}

