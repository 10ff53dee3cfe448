"""The map's parameters as plain arrays: what the mapper optimises, the PLY stores and snapshots publish.

Stored the way 3DGS stores them (SPEC.md section 3): means (K,3) m NED; log_scales (K,3), the log of
the 1-sigma semi-axes in m; quats_wxyz (K,4), not necessarily normalised; opacity_logits (K,);
f_dc (K,3), the degree-0 SH coefficients (colour = 0.5 + SH_C0 * f_dc); f_rest (K,M), higher SH
coefficients (M may be 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SH_C0 = 0.28209479177387814  # degree-0 spherical harmonic


def logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=float), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


@dataclass(frozen=True)
class Gaussians:
    """Raw 3DGS parameters of K Gaussians (see the module docstring)."""

    means: np.ndarray
    log_scales: np.ndarray
    quats_wxyz: np.ndarray
    opacity_logits: np.ndarray
    f_dc: np.ndarray
    f_rest: np.ndarray

    @classmethod
    def from_geometry(cls, means, quats_wxyz, semi_axes_m, opacities, colours_rgb) -> "Gaussians":
        """From activated values: semi-axes (m), opacities in (0,1), colours in [0,1]."""
        means = np.asarray(means, dtype=float).reshape(-1, 3)
        return cls(means, np.log(np.asarray(semi_axes_m, dtype=float).reshape(-1, 3)),
                   np.asarray(quats_wxyz, dtype=float).reshape(-1, 4), logit(opacities).reshape(-1),
                   (np.asarray(colours_rgb, dtype=float).reshape(-1, 3) - 0.5) / SH_C0,
                   np.zeros((means.shape[0], 0)))

    @classmethod
    def empty(cls) -> "Gaussians":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0), np.zeros((0, 3)),
                   np.zeros((0, 0)))

    def __len__(self) -> int:
        return self.means.shape[0]

    def semi_axes(self, confidence_scale: float = 1.0) -> np.ndarray:
        """1-sigma semi-axes in metres, times the confidence factor (SPEC.md section 3)."""
        return np.exp(self.log_scales) * confidence_scale

    def opacities(self) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-self.opacity_logits))

    def colours(self) -> np.ndarray:
        return np.clip(0.5 + SH_C0 * self.f_dc, 0.0, 1.0)

    def unit_quats(self) -> np.ndarray:
        n = np.linalg.norm(self.quats_wxyz, axis=1, keepdims=True)
        return self.quats_wxyz / np.where(n > 0, n, 1.0)

    def subset(self, index) -> "Gaussians":
        return Gaussians(self.means[index], self.log_scales[index], self.quats_wxyz[index],
                         self.opacity_logits[index], self.f_dc[index], self.f_rest[index])

    @staticmethod
    def concatenate(parts: "list[Gaussians]") -> "Gaussians":
        """Join maps; SH beyond degree 0 is kept only if every part has the same number."""
        parts = [p for p in parts if len(p)] or [Gaussians.empty()]
        rest = {p.f_rest.shape[1] for p in parts}
        keep = rest.pop() if len(rest) == 1 else 0
        return Gaussians(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                           ("means", "log_scales", "quats_wxyz", "opacity_logits", "f_dc")),
                         np.concatenate([p.f_rest[:, :keep] for p in parts]))
