"""The daemon's configuration: one YAML file, frozen dataclasses, validated before anything starts.

Usage:
    cfg = load_config("/etc/safer-splat/config.yaml")   # raises ConfigError
    cfg.control.safety_tick_hz, cfg.vehicle.url.device, cfg.filter   # a filter.FilterConfig

Every key is documented in `config/default.yaml` (a test keeps that file and these dataclasses equal).
Each room declares the sections it reads in its settings.py (link: vehicle, ground_stations, companion;
control: control, policy, unseen_space; perception: map, mapping; sensors: sensors) as pydantic
dataclasses whose declarations are the checks (companion.service.settings); this module adds telemetry,
logging and the filter's section, the rules between keys, and the loading. Validation is strict because
a typo in a safety parameter must stop the service, not fall back to a default silently: unknown keys,
duplicate keys, wrong types, non-finite numbers and out-of-range values are all a `ConfigError` whose
message names the key path (`control.safety_tick_hz`, `ground_stations[1].url`), the bad value and what
is allowed. The YAML is read with PyYAML's safe loader plus two fixes: `1e6` is a number (YAML 1.2), and
a key given twice in one mapping is an error.
"""

from __future__ import annotations

import dataclasses
import io
import re
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BeforeValidator, Field, PlainValidator, TypeAdapter, ValidationError

from filter import FilterConfig

from companion.control.settings import (AutopilotConfig, ControlConfig, EstimateConfig, ModelWatchConfig, PolicyConfig,
                                       UnseenSpaceConfig)
from companion.link.settings import (KEY_SOURCES, CompanionConfig, GroundStationConfig, SigningConfig, VehicleConfig,
                                     named_stations)
from companion.link.url import LinkUrl
from companion.perception.settings import MapConfig, MappingConfig
from companion.sensors.settings import SensorsConfig
from companion.service.settings import (SECTION, Bool, ConfigError, Int, OptionalPath, Real, Section, Str, config_error,
                                        describe, empty_is_default, invalid, num, section, unknown_key)

__all__ = ["ConfigError", "ControlConfig", "DaemonConfig", "GroundStationConfig", "LinkUrl", "PolicyConfig",
           "SigningConfig", "config_from_dict", "load_config"]


@section
class TelemetryConfig:
    rate_hz: Real = num(4.0, 0.0, 50.0, lo_open=True, unit="Hz")
    tlog_path: OptionalPath = None
    status_path: OptionalPath = None


LOG_LEVELS = ("debug", "info", "warning", "error")


@section
class LoggingConfig:
    level: Literal[LOG_LEVELS] = "info"


# --- filter: every FilterConfig field, its type checked here (strictly, as above), its range by FilterConfig

_FILTER_TYPES = typing.get_type_hints(FilterConfig)
_STRICT = {float: Real, int: Int, bool: Bool, str: Str}
_FILTER_ERROR = re.compile(r"FilterConfig\.(\w+)=.*? is invalid: must be (.*)$", re.S)


def _strict(tp):
    """`tp` with its scalars strict (float, int, bool, str, inside Optional and tuple)."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple:
        return tuple[tuple(_strict(a) for a in args)]
    if isinstance(tp, types.UnionType):
        return _strict(next(a for a in args if a is not type(None))) | None
    return _STRICT.get(tp, tp)


_FILTER_FIELDS = {name: TypeAdapter(_strict(tp), config=SECTION) for name, tp in _FILTER_TYPES.items()}


def _filter_section(d):
    if isinstance(d, FilterConfig):
        return d
    if not isinstance(d := empty_is_default(d), dict):
        raise ValueError(f"must be a mapping of keys to values, got {d!r}")
    values = {}
    for name, v in d.items():
        if name not in _FILTER_FIELDS:
            raise ConfigError(str(name), unknown_key(str(name), "filter", list(_FILTER_FIELDS)))
        try:
            values[name] = _FILTER_FIELDS[name].validate_python(v)
        except ValidationError:
            raise invalid(name, v, describe(_FILTER_TYPES[name])) from None
    try:
        return FilterConfig(**values)
    except (ValueError, TypeError) as exc:
        if (m := _FILTER_ERROR.match(str(exc))) and m.group(1) in _FILTER_FIELDS:
            raise invalid(m.group(1), d.get(m.group(1), getattr(FilterConfig, m.group(1), None)), m.group(2)) from exc
        raise ValueError(f"rejected by FilterConfig: {exc}") from exc


# ---------------------------------------------------------------------------------------------------
# the whole file


@section
class DaemonConfig:
    """Everything the daemon reads from its YAML file (see config/default.yaml for every key)."""

    vehicle: Section[VehicleConfig] = Field(default_factory=VehicleConfig)
    ground_stations: Annotated[tuple[GroundStationConfig, ...], BeforeValidator(named_stations)] = Field(
        default_factory=lambda: (GroundStationConfig(),), min_length=1)
    companion: Section[CompanionConfig] = Field(default_factory=CompanionConfig)
    filter: Annotated[FilterConfig, PlainValidator(_filter_section)] = Field(default_factory=FilterConfig)
    control: Section[ControlConfig] = Field(default_factory=ControlConfig)
    policy: Section[PolicyConfig] = Field(default_factory=PolicyConfig)
    map: Section[MapConfig] = Field(default_factory=MapConfig)
    telemetry: Section[TelemetryConfig] = Field(default_factory=TelemetryConfig)
    logging: Section[LoggingConfig] = Field(default_factory=LoggingConfig)
    sensors: Section[SensorsConfig] = Field(default_factory=SensorsConfig)
    mapping: Section[MappingConfig] = Field(default_factory=MappingConfig)
    unseen_space: Section[UnseenSpaceConfig] = Field(default_factory=UnseenSpaceConfig)
    estimate: Section[EstimateConfig] = Field(default_factory=EstimateConfig)
    model_watch: Section[ModelWatchConfig] = Field(default_factory=ModelWatchConfig)
    autopilot: Section[AutopilotConfig] = Field(default_factory=AutopilotConfig)

    def __post_init__(self):
        _check_cross_fields(self)

    @staticmethod
    def defaults() -> DaemonConfig:
        return DaemonConfig()

    @property
    def signing_enabled(self) -> bool:
        return self.vehicle.signing.enabled or any(g.signing.enabled for g in self.ground_stations)

    def summary(self) -> list[str]:
        """A few human lines for `check-config` and the start-up log (never the signing keys)."""
        f, c, v = self.filter, self.control, self.vehicle
        robot = (f"ellipsoid {f.robot_semi_axes_m} m" if f.robot_semi_axes_m is not None
                 else f"sphere r={f.robot_radius_m:g} m")
        lines = [f"vehicle: {v.url} (system {v.system_id}, autopilot component {v.autopilot_component_id}), "
                 f"{v.signing.describe()}"]
        for g in self.ground_stations:
            lines.append(f"ground station {g.name}: {g.url}, {g.signing.describe()}")
        if self.signing_enabled:
            lines.append("signing timestamps: " + (self.companion.signing_timestamp_path
                                                   or "not persisted (wall clock only)"))
        lines.append(f"companion: component {self.companion.component_id}, heartbeat {self.companion.heartbeat_hz:g} Hz")
        lines.append(f"filter: {f.variant}, {robot} + eps {f.epsilon_m:g} m, alpha {f.alpha:g}/s, beta {f.beta:g}/s, "
                     f"accel limit {f.accel_limit_mps2:g} m/s^2")
        lines.append(f"control: {'enabled' if c.enabled else 'DISABLED (setpoints pass unfiltered)'}, "
                     f"safety tick {c.safety_tick_hz:g} Hz, odometry timeout {c.odometry_timeout_s:g} s, "
                     f"setpoint timeout {c.setpoint_timeout_s:g} s, brake to hover {c.brake_hover_s:g} s")
        passing = [k for k, val in dataclasses.asdict(self.policy).items() if val == "pass"]
        lines.append("policy: passed unfiltered: " + (", ".join(passing) if passing else "nothing"))
        src = {"scene": f"scene {self.map.scene}", "ply": f"ply {self.map.ply_path}", "none": "empty, built online"}
        lines.append(f"map: {src[self.map.source]}, confidence scale {self.map.confidence_scale:g}")
        m = self.mapping
        lines.append("online mapping: " + (
            f"worker up to {m.capacity} Gaussians, snapshots <= {m.publish_max_hz:g} Hz, {m.torch_threads} torch "
            f"thread(s), nice {m.nice}, saved to {m.save_path or 'nowhere'} on shutdown"
            if m.enabled and self.sensors.enabled else "off (" + ("no sensor source" if m.enabled else "disabled") + ")"))
        u = self.unseen_space
        lines.append(f"unseen space: {u.mode}, creep {u.creep_speed_mps:g} m/s, start clearance "
                     f"{u.start_clearance_m:g} m, take-off column {u.takeoff_column_m:g} m, {u.voxel_m:g} m voxels, depth frees up to {u.max_range_m:g} m")
        lines.append(f"telemetry: {self.telemetry.rate_hz:g} Hz, tlog {self.telemetry.tlog_path or 'off'}; "
                     f"log level {self.logging.level}")
        lines.append(f"sensors: {self.sensors.describe()}")
        return lines


def _check_cross_fields(cfg: DaemonConfig) -> None:
    """The rules between keys; each error names the key to change."""
    names = [g.name for g in cfg.ground_stations]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(f"ground_stations[{i}].name", f"{n!r} is invalid: must be unique "
                                                            f"(ground_stations[{names.index(n)}] has it too)")
    if cfg.companion.component_id == cfg.vehicle.autopilot_component_id:
        raise ConfigError("companion.component_id",
                          f"{cfg.companion.component_id!r} is invalid: must differ from "
                          "vehicle.autopilot_component_id (both share vehicle.system_id)")
    signings = [("vehicle.signing", cfg.vehicle.signing)] + [
        (f"ground_stations[{i}].signing", g.signing) for i, g in enumerate(cfg.ground_stations)]
    for key, s in signings:
        given = [k for k in KEY_SOURCES if getattr(s, k) is not None]
        if len(given) > 1:
            raise ConfigError(f"{key}.{given[1]}", f"is set together with {key}.{given[0]}: give one key source "
                                                   f"({', '.join(KEY_SOURCES)}), or none for an unsigned link")

    links = [("vehicle.url", cfg.vehicle.url)] + [
        (f"ground_stations[{i}].url", g.url) for i, g in enumerate(cfg.ground_stations)]
    for i, (key, url) in enumerate(links):
        for other_key, other in links[:i]:
            if why := url.clash(other):
                raise ConfigError(key, f"{str(url)!r} is invalid: {other_key} {why}")
        for other_key, other in links:
            if url.sends_to(other):
                raise ConfigError(key, f"{str(url)!r} is invalid: it sends to this daemon's own {other_key} ({other}), "
                                       "a routing loop")

    if cfg.map.source == "ply" and cfg.map.ply_path is None:
        raise ConfigError("map.ply_path", "None is invalid: must be a PLY file path when map.source is ply")
    c = cfg.control
    tick_s = 1.0 / c.safety_tick_hz
    if c.odometry_timeout_s < 2 * tick_s:
        raise ConfigError("control.odometry_timeout_s",
                          f"{c.odometry_timeout_s!r} is invalid: must be >= two safety ticks "
                          f"({2 * tick_s:g} s at control.safety_tick_hz={c.safety_tick_hz:g})")
    s = cfg.sensors
    for key, m in (("sensors.camera.mount", s.camera.mount), ("sensors.depth.mount", s.depth.mount)):
        for name, size in (("cx", m.width), ("cy", m.height)):
            if not -0.5 <= getattr(m, name) <= size - 0.5:
                raise invalid(f"{key}.{name}", getattr(m, name), f"inside the image: in [-0.5, {size - 0.5:g}] "
                                                                  f"for {'width' if name == 'cx' else 'height'} {size}")
    k = s.keyframes
    if k.min_interval_s > k.interval_s:
        raise invalid("sensors.keyframes.min_interval_s", k.min_interval_s,
                       f"<= sensors.keyframes.interval_s ({k.interval_s:g})")
    if s.replay_dir is not None and (s.camera.source is not None or s.depth.stream is not None):
        live = "sensors.camera.source" if s.camera.source is not None else "sensors.depth.stream"
        raise ConfigError("sensors.replay_dir", f"is set together with {live}: a replay replaces the live sensors "
                                                "(set them to null, or replay_dir to null)")


# ---------------------------------------------------------------------------------------------------
# loading


class _Loader(yaml.SafeLoader):
    """Safe loader with YAML 1.2 floats (1e6) and duplicate keys as errors."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _construct_mapping(loader: _Loader, node: yaml.MappingNode, deep: bool = False):
    seen = {}
    for key_node, _ in node.value:
        k = loader.construct_object(key_node, deep=deep)
        if k in seen:
            raise ConfigError("", f"key {k!r} is given twice (lines {seen[k] + 1} and {key_node.start_mark.line + 1})")
        seen[k] = key_node.start_mark.line
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_DAEMON = TypeAdapter(DaemonConfig)


def config_from_dict(d: Any) -> DaemonConfig:
    """Validate a parsed YAML document (a mapping of sections) into a DaemonConfig."""
    if not isinstance(d := empty_is_default(d), dict):
        raise ConfigError("", "the config must be a mapping of section names (" + ", ".join(
            DaemonConfig.__pydantic_fields__) + f") to sections, got {d!r}")
    try:
        return _DAEMON.validate_python(d)
    except ValidationError as exc:
        raise config_error(exc.errors()[0], DaemonConfig) from None


def load_config(path: str | Path) -> DaemonConfig:
    """Read and validate one YAML file. Every failure (missing, unreadable, bad YAML, bad value) is a
    ConfigError whose message starts with the file name."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("", f"cannot read the config file: {exc.strerror if isinstance(exc, OSError) else exc}",
                          path) from exc
    try:
        stream = io.StringIO(text)
        stream.name = str(path)  # PyYAML's marks then name the file, not "<unicode string>"
        doc = yaml.load(stream, Loader=_Loader)  # noqa: S506 - _Loader is a SafeLoader
        if doc is None:
            raise ConfigError("", "is empty (write `{}` to run on the defaults)")
        return config_from_dict(doc)
    except ConfigError as exc:
        raise ConfigError(exc.key, exc.problem, path) from exc
    except yaml.YAMLError as exc:
        raise ConfigError("", f"not valid YAML: {exc}", path) from exc
