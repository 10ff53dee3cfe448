"""Built-in scenes: named worlds whose synthetic splat map the daemon can start from, supplied from outside.

The drone's package holds no scenes and never imports the package that has them. A package that has scenes
(the loopback simulator, `sitl_tests.scene_maps`) declares a provider under the entry-point group
`safer_splat.scenes`; `register` adds one in-process. A provider is any object (a module will do) with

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

GROUP = "safer_splat.scenes"

_providers: list[Any] = []
_loaded_entry_points = False


def register(provider: Any) -> None:
    """Add a provider (looked up after those declared as entry points)."""
    if provider not in _providers:
        _providers.append(provider)


def providers() -> list[Any]:
    """The declared providers (loaded on first use) and the registered ones; one that fails to load is left out."""
    global _loaded_entry_points
    if not _loaded_entry_points:
        _loaded_entry_points = True
        declared = []
        for ep in entry_points(group=GROUP):
            try:
                declared.append(ep.load())
            except ImportError:  # declared by a package that is not importable here: no scenes from it
                continue
        _providers[:0] = [p for p in declared if p not in _providers]
    return list(_providers)


def scene_names() -> list[str]:
    """Every built-in scene name, sorted; [] without a provider."""
    return sorted({n for p in providers() for n in p.names()})


def provider_of(name: str) -> Any | None:
    """The first provider that knows scene `name`, or None."""
    return next((p for p in providers() if name in p.names()), None)
