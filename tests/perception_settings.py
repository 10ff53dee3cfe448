"""What `companion.perception.pipeline.Perception` asks of the online map: the settings it passes to
`OnlineMap.from_settings`, captured without starting a worker."""

from __future__ import annotations

import companion.perception.pipeline as perception_module
from companion.config import config_from_dict


def online_map_settings(monkeypatch, config: dict) -> dict:
    """Build a Perception from `config` (a daemon config dict) with OnlineMap replaced by a recorder;
    returns the keyword settings it passed."""
    settings = {}

    class CapturingOnlineMap:
        @classmethod
        def from_settings(cls, on_map, **kw):
            settings.update(kw)
            return cls()

    monkeypatch.setattr(perception_module, "OnlineMap", CapturingOnlineMap)
    perception_module.Perception(config_from_dict(config), on_map=lambda m: None)
    return settings
