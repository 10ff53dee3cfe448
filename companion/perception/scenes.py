"""Built-in scenes: named worlds whose synthetic splat map the daemon can start from, supplied from outside.

The drone's package holds no scenes and never imports the package that has them. A package that has scenes
(the loopback simulator, `sitl_tests.scene_maps`) declares a provider under the entry-point group
`safer_splat.scenes`. A provider is any object (a module will do) with

    names() -> list[str]                                  the scenes it knows
    splat_map(name, confidence_scale) -> EllipsoidSet     the scene's synthetic splat map (m, NED; semi-axes
                                                          times confidence_scale)
    score_map(name, meta, keyframes, gaussians) -> dict   geometry figures of a map built from a recording
                                                          of that scene ({} when it cannot score it)

Without a provider there are no built-in scenes: `map.source: scene` is refused with that reason.
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Any

import structlog

log = structlog.get_logger("safer_splat")
GROUP = "safer_splat.scenes"

_providers: list[Any] | None = None  # loaded on first use


def providers() -> list[Any]:
    """The declared providers; one whose package cannot be imported here is left out, with a log line."""
    global _providers
    if _providers is None:
        _providers = []
        for ep in entry_points(group=GROUP):
            try:
                _providers.append(ep.load())
            except ImportError as exc:  # declared by a package that is not importable here: no scenes from it
                log.warning("scene_provider_unavailable", provider=ep.value, error=str(exc))
    return list(_providers)


def scene_names() -> list[str]:
    """Every built-in scene name, sorted; [] without a provider."""
    return sorted({n for p in providers() for n in p.names()})


def provider_of(name: str) -> Any | None:
    """The first provider that knows scene `name`, or None."""
    return next((p for p in providers() if name in p.names()), None)
