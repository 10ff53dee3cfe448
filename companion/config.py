"""The daemon's configuration: one YAML file, frozen dataclasses, validated before anything starts.

Usage:
    cfg = load_config("/etc/safer-splat/config.yaml")   # raises ConfigError
    cfg.control.safety_tick_hz, cfg.vehicle.url.device, cfg.filter   # a filter.FilterConfig

Every key is documented in `config/default.yaml` (a test keeps that file and these dataclasses equal).
Validation is strict because a typo in a safety parameter must stop the service, not fall back to a
default silently: unknown keys, duplicate keys, wrong types, non-finite numbers and out-of-range values
are all a `ConfigError` whose message names the key path (`control.safety_tick_hz`,
`ground_stations[1].url`), the bad value and what is allowed.

The YAML is read with PyYAML's safe loader plus two fixes: `1e6` is a number (YAML 1.2; PyYAML's
YAML 1.1 reads it as text), and a key given twice in one mapping is an error (PyYAML keeps the last).
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import io
import ipaddress
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from filter import FilterConfig

from companion.perception import scenes

KEY_LEN = 32  # bytes of a MAVLink 2 signing key


class ConfigError(ValueError):
    """A configuration value is unusable.

    key: the dotted key path ('control.safety_tick_hz', 'ground_stations[1].url'; '' for the whole
    file); problem: what is wrong and what is allowed; file: the YAML file, when there is one.
    """

    def __init__(self, key: str, problem: str, file: str | Path | None = None):
        self.key, self.problem, self.file = key, problem, file
        where = (f"{file}: " if file is not None else "") + (f"{key}: " if key else "")
        super().__init__(where + problem)


def _invalid(key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(key, f"{value!r} is invalid: must be {allowed}")


# ---------------------------------------------------------------------------------------------------
# link URLs

LINK_KINDS = ("udpin", "udpout", "tcp", "serial")
SERIAL_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
                1000000, 1500000, 2000000, 3000000)
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_URL_FORMS = ("udpin:HOST:PORT (listen), udpout:HOST:PORT (send to), tcp:HOST:PORT (connect to), "
              "serial:/dev/DEVICE:BAUD")


@dataclass(frozen=True)
class LinkUrl:
    """A MAVLink endpoint in pymavlink's notation.

    kind: "udpin" (bind HOST:PORT and answer whoever sends), "udpout" (send to HOST:PORT),
    "tcp" (connect to HOST:PORT as a client), "serial" (DEVICE at BAUD). host/port are None for
    serial; device/baud are None otherwise. IPv6 hosts are written in brackets: udpin:[::]:14550.
    """

    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None

    @staticmethod
    def parse(text: Any, key: str = "url", kinds: tuple[str, ...] = LINK_KINDS) -> LinkUrl:
        """Parse 'kind:...'; raise ConfigError naming `key` unless it is one of `kinds`."""
        forms = ", ".join(f for f in _URL_FORMS.split(", ") if f.split(":")[0] in kinds)
        if not isinstance(text, str):
            raise _invalid(key, text, f"a string, one of {forms}")
        kind, sep, rest = text.strip().partition(":")
        if not sep or kind not in kinds:
            raise _invalid(key, text, f"one of {forms}")
        if kind == "serial":
            device, sep, baud_text = rest.rpartition(":")
            if not sep or not device.startswith("/dev/") or len(device) <= len("/dev/") or " " in device:
                raise _invalid(key, text, "serial:/dev/DEVICE:BAUD, e.g. serial:/dev/ttyACM0:921600")
            if not baud_text.isdigit() or int(baud_text) not in SERIAL_BAUDS:
                raise _invalid(key, text, f"serial:/dev/DEVICE:BAUD with BAUD one of {SERIAL_BAUDS}")
            return LinkUrl(kind, device=device, baud=int(baud_text))
        host, sep, port_text = rest.rpartition(":")
        if host.startswith("[") and host.endswith("]"):
            try:
                host = str(ipaddress.IPv6Address(host[1:-1]))
            except ValueError:
                raise _invalid(key, text, f"{kind}:HOST:PORT with a valid IPv6 address in brackets") from None
        elif not sep or not (_is_ipv4(host) or _HOSTNAME.match(host)):
            raise _invalid(key, text, f"{kind}:HOST:PORT with HOST an IPv4 address, [IPv6] or a hostname")
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise _invalid(key, text, f"{kind}:HOST:PORT with PORT in 1..65535")
        if kind != "udpin" and _is_wildcard(host):
            raise _invalid(key, text, f"{kind}:HOST:PORT with a real HOST to reach ({host} only makes sense "
                                      "to listen on: udpin)")
        return LinkUrl(kind, host=host, port=int(port_text))

    @property
    def listens(self) -> bool:
        """True when the link binds a local port (and so can collide with another link)."""
        return self.kind == "udpin"

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


def _is_ipv4(host: str) -> bool:
    try:
        ipaddress.IPv4Address(host)
        return True
    except ValueError:
        return False


def _is_wildcard(host: str) -> bool:
    return host in ("0.0.0.0", "::")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------------
# value checkers: each takes (value, key) and returns the value to store or raises ConfigError

Check = Callable[[Any, str], Any]


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def number(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, unit: str = "") -> Check:
    """A finite number in [lo, hi] ((lo, hi] with lo_open), stored as float."""
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"<= {hi:g}")
    allowed = "a finite number" + (" " + " and ".join(parts) if parts else "") + (f" ({unit})" if unit else "")

    def check(v, key):
        ok = _is_number(v) and math.isfinite(v)
        ok = ok and (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or v <= hi)
        if not ok:
            raise _invalid(key, v, allowed)
        return float(v)

    return check


def integer(lo: int, hi: int | None = None) -> Check:
    allowed = f"an integer >= {lo}" if hi is None else f"an integer in {lo}..{hi}"

    def check(v, key):
        if not (isinstance(v, int) and not isinstance(v, bool)) or v < lo or (hi is not None and v > hi):
            raise _invalid(key, v, allowed)
        return v

    return check


def choice(*values: str) -> Check:
    def check(v, key):
        if not isinstance(v, str) or v not in values:
            raise _invalid(key, v, "one of " + ", ".join(values))
        return v

    return check


def boolean(v, key):
    if not isinstance(v, bool):
        raise _invalid(key, v, "true or false")
    return v


def optional_path(v, key):
    if v is None:
        return None
    if not isinstance(v, str) or not v.strip() or "\0" in v:
        raise _invalid(key, v, "null or a file path")
    return v


def numbers(n: int, optional: bool = False) -> Check:
    allowed = f"a list of {n} finite numbers" + (" or null" if optional else "")

    def check(v, key):
        if v is None and optional:
            return None
        if not isinstance(v, (list, tuple)) or len(v) != n or not all(_is_number(x) and math.isfinite(x) for x in v):
            raise _invalid(key, v, allowed)
        return tuple(float(x) for x in v)

    return check


def _optional(inner: Check) -> Check:
    def check(v, key):
        return None if v is None else inner(v, key)

    return check


def _setting(default, check: Check, default_factory=None):
    if default_factory is not None:
        return field(default_factory=default_factory, metadata={"check": check})
    return field(default=default, metadata={"check": check})


def _mapping(d: Any, key: str, cls) -> dict:
    """`d` as a dict whose keys are all fields of `cls`; None (an empty YAML section) is {}."""
    if d is None:
        return {}
    where = key or "the config file"
    if not isinstance(d, dict):
        if not key:
            raise ConfigError("", "the config must be a mapping of section names (" + ", ".join(
                f.name for f in dataclasses.fields(cls)) + f") to sections, got {d!r}")
        raise ConfigError(key, f"must be a mapping of keys to values, got {d!r}")
    names = [f.name for f in dataclasses.fields(cls)]
    for k in d:
        if k not in names:
            close = difflib.get_close_matches(str(k), names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"{key}.{k}" if key else str(k),
                              f"unknown key in {where} (allowed: {', '.join(names)}){hint}")
    return d


def _build(cls, d: Any, key: str):
    """An instance of the dataclass `cls` from mapping `d`, every field through its checker."""
    d = _mapping(d, key, cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in d:
            values[f.name] = f.metadata["check"](d[f.name], f"{key}.{f.name}" if key else f.name)
    return cls(**values)


# ---------------------------------------------------------------------------------------------------
# sections


def _vehicle_url(v, key):
    return LinkUrl.parse(v, key)


def _gcs_url(v, key):
    return LinkUrl.parse(v, key, kinds=("udpin", "udpout", "tcp"))


def _name(v, key):
    if not isinstance(v, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,32}", v):
        raise _invalid(key, v, "1-32 characters of A-Z a-z 0-9 _ - (it names the link in logs)")
    return v


# --- MAVLink 2 signing

#: Messages an endpoint may accept without a signature: telemetry radios inject them unsigned (the
#: MAVLink signing spec suggests RADIO_STATUS), and none of them can command the vehicle.
UNSIGNED_ACCEPTABLE = ("RADIO_STATUS", "RADIO")
_KEY_SOURCES = ("key_hex", "key_file", "passphrase")


def _hex_key(text: str, key: str, what: str) -> bytes:
    """32 bytes from 64 hex characters; the message says what is wrong, never what the key is."""
    if not re.fullmatch(r"[0-9A-Fa-f]{64}", text):
        raise ConfigError(key, f"{what} must be 64 hex characters (32 bytes), got {len(text)} characters"
                               + ("" if re.fullmatch(r"[0-9A-Fa-f]*", text) else " with non-hex characters"))
    return bytes.fromhex(text)


def _nonzero(secret: bytes, key: str) -> bytes:
    if not any(secret):
        raise ConfigError(key, "is all zeros (SETUP_SIGNING's \"signing off\"): use a random key, "
                               "e.g. `openssl rand -hex 32`")
    return secret


def _key_hex(v, key):
    if v is None:
        return None
    if not isinstance(v, str):
        raise ConfigError(key, f"must be null or a quoted string of 64 hex characters, got a {type(v).__name__} "
                               "(quote the key: YAML reads an all-digit key as a number)")
    _nonzero(_hex_key(v, key, "the key"), key)
    return v.lower()


def read_key_file(path: str, key: str = "key_file") -> bytes:
    """The key in a key file: 64 hex characters (surrounding whitespace ignored) or 32 raw bytes.
    The file must not be readable by every user. Raises ConfigError naming `key`."""
    try:
        st = os.stat(path)
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(key, f"{path!r}: cannot read the key file: {exc.strerror}") from exc
    if st.st_mode & 0o004:
        raise ConfigError(key, f"{path!r}: the key file is readable by every user: `chmod 600 {path}` "
                               "(and owned by the service user)")
    if len(data) == KEY_LEN and not re.fullmatch(rb"\s*[0-9A-Fa-f]*\s*", data):
        return _nonzero(data, key)
    try:
        text = data.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ConfigError(key, f"{path!r}: must hold 64 hex characters or exactly {KEY_LEN} raw bytes, "
                               f"got {len(data)} bytes") from None
    return _nonzero(_hex_key(text, key, f"{path!r}: the key file"), key)


def _key_file(v, key):
    if v is None:
        return None
    path = optional_path(v, key)
    read_key_file(path, key)
    return path


def _passphrase(v, key):
    if v is None:
        return None
    if not isinstance(v, str) or not v:
        raise ConfigError(key, f"must be null or a non-empty quoted string, got a {type(v).__name__}")
    return v


def _unsigned_names(v, key):
    allowed = "a list of message names, each one of " + ", ".join(UNSIGNED_ACCEPTABLE) + " (or [] for none)"
    if not isinstance(v, (list, tuple)) or not all(isinstance(n, str) for n in v):
        raise _invalid(key, v, allowed)
    for n in v:
        if n not in UNSIGNED_ACCEPTABLE:
            raise _invalid(key, v, allowed + f"; {n} could be forged by anyone on the link")
    return tuple(dict.fromkeys(v))


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing on one endpoint; off unless exactly one key source is set.

    key_hex (64 hex characters), key_file (a file holding 64 hex characters or 32 raw bytes) or
    passphrase (hashed with SHA-256 into the key, as QGroundControl and MAVProxy do). link_id: the
    link id of the frames the daemon signs on this endpoint. accept_unsigned: messages accepted
    without a signature (see UNSIGNED_ACCEPTABLE). The secret is never printed (repr=False).
    """

    key_hex: str | None = field(default=None, repr=False, metadata={"check": _key_hex})
    key_file: str | None = _setting(None, _key_file)
    passphrase: str | None = field(default=None, repr=False, metadata={"check": _passphrase})
    link_id: int = _setting(200, integer(0, 255))
    accept_unsigned: tuple[str, ...] = _setting(("RADIO_STATUS",), _unsigned_names)

    @property
    def enabled(self) -> bool:
        return any(getattr(self, k) is not None for k in _KEY_SOURCES)

    @property
    def key_source(self) -> str | None:
        return next((k for k in _KEY_SOURCES if getattr(self, k) is not None), None)

    def secret_key(self, key: str = "signing") -> bytes | None:
        """The 32-byte key (None when signing is off); reads key_file now. Raises ConfigError."""
        if self.key_hex is not None:
            return bytes.fromhex(self.key_hex)
        if self.key_file is not None:
            return read_key_file(self.key_file, f"{key}.key_file")
        if self.passphrase is not None:
            return hashlib.sha256(self.passphrase.encode("utf-8")).digest()
        return None

    def describe(self) -> str:
        """'unsigned' or 'signed (passphrase, link id 200, unsigned accepted: RADIO_STATUS)': no secret."""
        if not self.enabled:
            return "unsigned"
        return (f"signed ({self.key_source.replace('_', ' ')}, link id {self.link_id}, unsigned accepted: "
                f"{', '.join(self.accept_unsigned) or 'nothing'})")


def _signing(v, key):
    cfg = _build(SigningConfig, v, key)
    given = [k for k in _KEY_SOURCES if getattr(cfg, k) is not None]
    if len(given) > 1:
        raise ConfigError(f"{key}.{given[1]}", f"is set together with {key}.{given[0]}: give one key source "
                                               f"({', '.join(_KEY_SOURCES)}), or none for an unsigned link")
    return cfg


@dataclass(frozen=True)
class VehicleConfig:
    """The link to the autopilot and who it is."""

    url: LinkUrl = _setting(LinkUrl("udpin", "0.0.0.0", 14540), _vehicle_url)
    system_id: int = _setting(1, integer(1, 255))
    autopilot_component_id: int = _setting(1, integer(1, 255))
    signing: SigningConfig = _setting(None, _signing, SigningConfig)


@dataclass(frozen=True)
class GroundStationConfig:
    """One ground-station / teleop endpoint, with its MAVLink 2 signing (off by default)."""

    name: str = _setting("gcs", _name)
    url: LinkUrl = _setting(LinkUrl("udpin", "0.0.0.0", 14550), _gcs_url)
    signing: SigningConfig = _setting(None, _signing, SigningConfig)


def _ground_stations(v, key):
    if not isinstance(v, list) or not v:
        raise ConfigError(key, f"must be a list of at least one {{name, url, signing}}, got {v!r}")
    stations = []
    for i, item in enumerate(v):
        where = f"{key}[{i}]"
        item = _mapping(item, where, GroundStationConfig)
        for required in ("name", "url"):
            if required not in item:
                raise ConfigError(f"{where}.{required}", "is required for every ground station")
        stations.append(_build(GroundStationConfig, item, where))
    return tuple(stations)


@dataclass(frozen=True)
class CompanionConfig:
    """This daemon as a MAVLink component (same system id as the vehicle)."""

    component_id: int = _setting(191, integer(1, 255))
    heartbeat_hz: float = _setting(1.0, number(0.0, 10.0, lo_open=True, unit="Hz"))
    signing_timestamp_path: str | None = _setting(None, optional_path)


@dataclass(frozen=True)
class ControlConfig:
    """The control loop: safety tick, stale-input timeouts, braking and setpoint tracking."""

    enabled: bool = _setting(True, boolean)
    safety_tick_hz: float = _setting(50.0, number(50.0, 1000.0, unit="Hz; the filter must run at >= 50 Hz"))
    odometry_timeout_s: float = _setting(0.2, number(0.0, 5.0, lo_open=True, unit="s"))
    setpoint_timeout_s: float = _setting(0.5, number(0.0, 10.0, lo_open=True, unit="s"))
    brake_hover_s: float = _setting(1.5, number(0.0, 30.0, unit="s"))
    brake_gain_per_s: float = _setting(2.0, number(0.0, 100.0, lo_open=True, unit="1/s"))
    velocity_tracking_gain_per_s: float = _setting(2.0, number(0.0, 100.0, lo_open=True, unit="1/s"))
    position_tracking_gain_per_s: float = _setting(1.0, number(0.0, 100.0, lo_open=True, unit="1/s"))
    # What the vehicle does with an acceleration command (filter.actuation): dead time, lag of the
    # horizontal and vertical axes, linear drag; the filter decides on the state the command will meet.
    actuation_dead_time_s: float = _setting(0.08, number(0.0, 1.0, unit="s"))
    actuation_lag_s: float = _setting(0.18, number(0.0, 2.0, unit="s"))
    actuation_lag_z_s: float = _setting(0.0, number(0.0, 2.0, unit="s"))
    actuation_drag_per_s: float = _setting(1.0, number(0.0, 10.0, unit="1/s"))
    # Age of the state estimate when its ODOMETRY arrives (estimator delay and transport), s.
    odometry_latency_s: float = _setting(0.012, number(0.0, 0.5, unit="s"))
    # The vehicle's extra acceleration (bias, drift) estimated from its velocity: low-pass time constant,
    # s (0: off), and the bound of the estimate per axis, m/s^2.
    disturbance_time_constant_s: float = _setting(1.0, number(0.0, 60.0, unit="s"))
    disturbance_limit_mps2: float = _setting(1.0, number(0.0, 5.0, unit="m/s^2"))
    # With online mapping: the pilot's speed held to what the map's lag allows (companion.control.speed_governor).
    speed_governor: bool = _setting(True, boolean)
    reveal_distance_m: float = _setting(2.0, number(0.0, 50.0, lo_open=True, unit="m"))
    speed_governor_gain_per_s: float = _setting(2.0, number(0.0, 100.0, lo_open=True, unit="1/s"))
    min_speed_limit_mps: float = _setting(0.3, number(0.0, 10.0, lo_open=True, unit="m/s"))


CONVERT_OR_REFUSE = ("convert", "refuse")
REFUSE_OR_PASS = ("refuse", "pass")


@dataclass(frozen=True)
class PolicyConfig:
    """The configurable rows of the ground-station policy table (companion.control.gcs_policy), while the filter
    is enabled.

    convert: turned into an acceleration demand by the tracking law, then filtered; refuse: dropped
    (and counted); pass: forwarded unfiltered (the filter cannot protect against it).
    """

    velocity_setpoints: str = _setting("convert", choice(*CONVERT_OR_REFUSE))
    position_setpoints: str = _setting("convert", choice(*CONVERT_OR_REFUSE))
    # Converted about the vehicle's GPS_GLOBAL_ORIGIN (refused while it is unknown): companion.control.global_frame.
    global_setpoints: str = _setting("convert", choice(*CONVERT_OR_REFUSE))
    attitude_targets: str = _setting("refuse", choice(*REFUSE_OR_PASS))
    manual_control: str = _setting("refuse", choice(*REFUSE_OR_PASS))
    rc_override: str = _setting("refuse", choice(*REFUSE_OR_PASS))
    reposition_commands: str = _setting("refuse", choice(*REFUSE_OR_PASS))
    autonomous_flight: str = _setting("refuse", choice(*REFUSE_OR_PASS))
    manual_modes: str = _setting("refuse", choice(*REFUSE_OR_PASS))
    land_and_takeoff_commands: str = _setting("pass", choice("pass", "refuse"))
    emergency_commands: str = _setting("pass", choice("pass", "refuse"))
    rtk_corrections: str = _setting("pass", choice("pass", "refuse"))


def _scene(v, key):
    if not isinstance(v, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", v):
        raise _invalid(key, v, "the name of a built-in scene")
    known = scenes.scene_names()  # [] without a scene provider: map_source then says none are installed
    if known and v not in known:
        raise _invalid(key, v, "one of " + ", ".join(known))
    return v


@dataclass(frozen=True)
class MapConfig:
    """Where the map starts from: a built-in scene, a 3DGS PLY prior map, or empty (built online)."""

    source: str = _setting("scene", choice("scene", "ply", "none"))
    scene: str = _setting("room", _scene)
    ply_path: str | None = _setting(None, optional_path)
    confidence_scale: float = _setting(1.0, number(0.0, 10.0, lo_open=True, unit="factor on the semi-axes"))


@dataclass(frozen=True)
class MappingConfig:
    """The online mapping worker (mapping.worker), active when a sensor source is configured."""

    enabled: bool = _setting(True, boolean)
    capacity: int = _setting(1_000_000, integer(1000, 20_000_000))
    publish_max_hz: float = _setting(2.0, number(0.0, 50.0, lo_open=True, unit="Hz"))
    refine_iterations: int = _setting(3, integer(0, 10_000))
    refine_keyframe_poses: bool = _setting(False, boolean)
    torch_threads: int = _setting(1, integer(1, 64))
    nice: int = _setting(10, integer(0, 19))
    save_path: str | None = _setting(None, optional_path)


@dataclass(frozen=True)
class UnseenSpaceConfig:
    """Space the sensors never observed (companion.control.unseen_space): block, limit_speed or ignore."""

    mode: str = _setting("block", choice("block", "limit_speed", "ignore"))
    creep_speed_mps: float = _setting(0.3, number(0.0, 5.0, lo_open=True, unit="m/s"))
    start_clearance_m: float = _setting(1.0, number(0.0, 10.0, unit="m"))
    takeoff_column_m: float = _setting(3.0, number(0.0, 50.0, unit="m"))
    voxel_m: float = _setting(0.1, number(0.02, 1.0, unit="m"))
    max_range_m: float = _setting(4.0, number(0.2, 50.0, unit="m"))
    no_return_free_m: float = _setting(0.0, number(0.0, 50.0, unit="m"))


@dataclass(frozen=True)
class TelemetryConfig:
    rate_hz: float = _setting(4.0, number(0.0, 50.0, lo_open=True, unit="Hz"))
    tlog_path: str | None = _setting(None, optional_path)
    status_path: str | None = _setting(None, optional_path)


LOG_LEVELS = ("debug", "info", "warning", "error")


@dataclass(frozen=True)
class LoggingConfig:
    level: str = _setting("info", choice(*LOG_LEVELS))


# --- sensors: camera, ToF depth, replay, mounts, pairing and keyframe selection (companion.sensors.intake)

#: R_body_to_cam of a sensor looking along body x: cam x = body y, cam y = body z, cam z = body x.
FORWARD_CAMERA = ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))


def _rotation(v, key):
    allowed = ("a rotation matrix as 3 rows of 3 finite numbers (v_cam = R_body_to_cam @ v_body; "
               "orthonormal to 1e-6, determinant +1, not a mirror)")
    if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(
            isinstance(r, (list, tuple)) and len(r) == 3 and all(_is_number(x) and math.isfinite(x) for x in r)
            for r in v)):
        raise _invalid(key, v, allowed)
    rows = tuple(tuple(float(x) for x in r) for r in v)
    gram = [[sum(a * b for a, b in zip(ri, rj)) for rj in rows] for ri in rows]
    if any(abs(gram[i][j] - (i == j)) > 1e-6 for i in range(3) for j in range(3)):
        raise _invalid(key, v, allowed)
    (a, b, c), (d, e, f), (g, h, i) = rows
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:
        raise _invalid(key, v, allowed)
    return rows


@dataclass(frozen=True)
class MountConfig:
    """A sensor's pinhole intrinsics (pixels; image size) and its extrinsic on the body (FRD):
    v_cam = R_body_to_cam @ v_body, optical centre at t_cam_in_body_m (mapping.camera.SensorMount)."""

    width: int = _setting(320, integer(1, 8192))
    height: int = _setting(240, integer(1, 8192))
    fx: float = _setting(160.0, number(0.0, lo_open=True, unit="pixels"))
    fy: float = _setting(160.0, number(0.0, lo_open=True, unit="pixels"))
    cx: float = _setting(159.5, number(unit="pixels"))
    cy: float = _setting(119.5, number(unit="pixels"))
    R_body_to_cam: tuple = _setting(FORWARD_CAMERA, _rotation)
    t_cam_in_body_m: tuple[float, float, float] = _setting((0.0, 0.0, 0.0), numbers(3))


def _mount(v, key):
    m = _build(MountConfig, v, key)
    for name, size in (("cx", m.width), ("cy", m.height)):
        if not -0.5 <= getattr(m, name) <= size - 0.5:
            raise _invalid(f"{key}.{name}", getattr(m, name), f"inside the image: in [-0.5, {size - 0.5:g}] "
                                                               f"for {'width' if name == 'cx' else 'height'} {size}")
    return m


def _camera_source(v, key):
    allowed = ("null (no camera), a device index 0..63 (a number: 0 is /dev/video0), a video file, an "
               "rtsp:// / http(s):// URL, or a GStreamer pipeline ending in appsink")
    if v is None:
        return None
    if isinstance(v, int) and not isinstance(v, bool):
        if not 0 <= v <= 63:
            raise _invalid(key, v, allowed)
        return v
    if not isinstance(v, str) or not v.strip() or "\0" in v:
        raise _invalid(key, v, allowed)
    if v.strip().isdigit():
        raise _invalid(key, v, allowed + "; write a device index without quotes")
    return v


def _depth_stream(v, key):
    if v is None:
        return None
    return LinkUrl.parse(v, key, kinds=("tcp",))


def _replay_dir(v, key):
    if v is None:
        return None
    path = optional_path(v, key)
    if not Path(path).is_dir():
        raise _invalid(key, v, "null or an existing directory holding a TUM RGB-D recording (rgb.txt, depth.txt, "
                               "groundtruth.txt)")
    return path


@dataclass(frozen=True)
class CameraConfig:
    """The RGB camera, read through OpenCV's cv2.VideoCapture (companion.sensors.sources)."""

    source: int | str | None = _setting(None, _camera_source)
    latency_s: float = _setting(0.0, number(0.0, 1.0, unit="s"))
    reconnect_s: float = _setting(1.0, number(0.01, 60.0, unit="s"))
    mount: MountConfig = _setting(None, _mount, MountConfig)


def _tof_mount() -> MountConfig:
    # 224 x 172, 100 deg horizontal field of view (the simulator's ToF, PMD Flexx2 class).
    return MountConfig(224, 172, 93.97915869185536, 93.97915869185536, 111.5, 85.5)


@dataclass(frozen=True)
class DepthConfig:
    """The ToF depth camera, through the sensor frame stream (README, "Sensor frame stream")."""

    stream: LinkUrl | None = _setting(None, _depth_stream)
    reconnect_s: float = _setting(1.0, number(0.01, 60.0, unit="s"))
    mount: MountConfig = _setting(None, _mount, _tof_mount)


@dataclass(frozen=True)
class KeyframesConfig:
    """Keyframe selection (mapping.keyframes.KeyframeConfig)."""

    translation_m: float = _setting(0.3, number(0.0, lo_open=True, unit="m"))
    rotation_deg: float = _setting(15.0, number(0.0, 180.0, lo_open=True, unit="deg"))
    interval_s: float = _setting(1.0, number(0.0, lo_open=True, unit="s"))
    min_interval_s: float = _setting(0.1, number(0.0, unit="s"))


def _keyframes(v, key):
    k = _build(KeyframesConfig, v, key)
    if k.min_interval_s > k.interval_s:
        raise _invalid(f"{key}.min_interval_s", k.min_interval_s, f"<= {key}.interval_s ({k.interval_s:g})")
    return k


@dataclass(frozen=True)
class SensorsConfig:
    """Sensor intake: sources, mounts, time matching, staleness, keyframe selection. The map's geometry
    needs the depth source only: without a camera (or while it delivers nothing) keyframes are
    depth-only, mapped grey (companion.sensors.intake)."""

    camera: CameraConfig = _setting(None, lambda v, k: _build(CameraConfig, v, k), CameraConfig)
    depth: DepthConfig = _setting(None, lambda v, k: _build(DepthConfig, v, k), DepthConfig)
    replay_dir: str | None = _setting(None, _replay_dir)
    replay_rate: float = _setting(1.0, number(0.0, 100.0, unit="x real time; 0 = as fast as possible"))
    pairing_tolerance_s: float = _setting(0.02, number(0.0, 0.5, lo_open=True, unit="s"))
    frame_wait_s: float = _setting(0.2, number(0.0, 5.0, lo_open=True, unit="s"))
    pose_max_gap_s: float = _setting(0.1, number(0.0, 1.0, lo_open=True, unit="s"))
    pose_history_size: int = _setting(512, integer(2, 100000))
    max_clock_error_s: float = _setting(0.01, number(0.0, 1.0, lo_open=True, unit="s"))
    timesync_interval_s: float = _setting(1.0, number(0.05, 60.0, unit="s"))
    timesync_max_rtt_s: float = _setting(0.05, number(0.0, 1.0, lo_open=True, unit="s"))
    odometry_latency_s: float = _setting(0.02, number(0.0, 1.0, lo_open=True, unit="s"))
    stale_timeout_s: float = _setting(1.0, number(0.0, 60.0, lo_open=True, unit="s"))
    keyframes: KeyframesConfig = _setting(None, _keyframes, KeyframesConfig)

    @property
    def enabled(self) -> bool:
        """Any source configured (else the map is only what it starts from)."""
        return self.replay_dir is not None or self.camera.source is not None or self.depth.stream is not None

    @property
    def has_depth(self) -> bool:
        """A depth source configured (a replay carries depth): keyframes, so the map's growth, need one."""
        return self.replay_dir is not None or self.depth.stream is not None

    def describe(self) -> str:
        if self.replay_dir is not None:
            return f"replay {self.replay_dir} at {self.replay_rate:g}x"
        if not self.enabled:
            return "none (the map does not grow)"
        # without a camera, keyframes are depth-only (companion.sensors.intake) unless the depth stream
        # carries RGB frames, as the simulator's does
        cam = repr(self.camera.source) if self.camera.source is not None else "off (grey map unless depth carries RGB)"
        tof = "off" if self.depth.stream is None else str(self.depth.stream)
        if not self.has_depth:  # a camera alone: every keyframe needs depth
            tof += " (no depth source: the camera alone cannot map, the map does not grow)"
        return f"camera {cam}, depth {tof}, pairing {self.pairing_tolerance_s:g} s, stale after {self.stale_timeout_s:g} s"


def _sensors(v, key):
    cfg = _build(SensorsConfig, v, key)
    if cfg.replay_dir is not None and (cfg.camera.source is not None or cfg.depth.stream is not None):
        live = f"{key}.camera.source" if cfg.camera.source is not None else f"{key}.depth.stream"
        raise ConfigError(f"{key}.replay_dir", f"is set together with {live}: a replay replaces the live sensors "
                                               "(set them to null, or replay_dir to null)")
    return cfg


# --- filter: every FilterConfig field, checked for type here and for range by FilterConfig itself


def _any_integer(v, key):
    if not isinstance(v, int) or isinstance(v, bool):
        raise _invalid(key, v, "an integer")
    return v


def _string(v, key):
    if not isinstance(v, str):
        raise _invalid(key, v, "a string")
    return v


def _filter_checker(annotation: str) -> Check:
    """A type checker from a FilterConfig field annotation ('float', 'float | None',
    'tuple[float, float, float]'); ranges are FilterConfig's to check."""
    ann = annotation.replace(" ", "")
    optional = ann.endswith("|None")
    base = ann[: -len("|None")] if optional else ann
    tup = re.fullmatch(r"tuple\[(float(,float)*)\]", base)
    if tup:
        return numbers(tup.group(1).count(",") + 1, optional)
    inner = {"float": number(), "int": _any_integer, "str": _string}.get(base)
    if inner is None:  # a field type this table does not know yet: FilterConfig validates it alone
        return lambda v, key: tuple(v) if isinstance(v, list) else v
    return _optional(inner) if optional else inner


_FILTER_FIELDS = {f.name: f for f in dataclasses.fields(FilterConfig)}
_FILTER_ERROR = re.compile(r"FilterConfig\.(\w+)=.*? is invalid: must be (.*)$", re.S)


def _filter_section(d: Any, key: str = "filter") -> FilterConfig:
    d = _mapping(d, key, FilterConfig)
    values = {name: _filter_checker(str(_FILTER_FIELDS[name].type))(v, f"{key}.{name}") for name, v in d.items()}
    try:
        return FilterConfig(**values)
    except (ValueError, TypeError) as exc:
        m = _FILTER_ERROR.match(str(exc))
        if m and m.group(1) in _FILTER_FIELDS:
            name = m.group(1)
            raise _invalid(f"{key}.{name}", values.get(name, getattr(FilterConfig, name, None)), m.group(2)) from exc
        raise ConfigError(key, f"rejected by FilterConfig: {exc}") from exc


# ---------------------------------------------------------------------------------------------------
# the whole file


@dataclass(frozen=True)
class DaemonConfig:
    """Everything the daemon reads from its YAML file (see config/default.yaml for every key)."""

    vehicle: VehicleConfig = _setting(None, lambda v, k: _build(VehicleConfig, v, k), VehicleConfig)
    ground_stations: tuple[GroundStationConfig, ...] = _setting(
        None, _ground_stations, lambda: (GroundStationConfig(),))
    companion: CompanionConfig = _setting(None, lambda v, k: _build(CompanionConfig, v, k), CompanionConfig)
    filter: FilterConfig = _setting(None, _filter_section, FilterConfig)
    control: ControlConfig = _setting(None, lambda v, k: _build(ControlConfig, v, k), ControlConfig)
    policy: PolicyConfig = _setting(None, lambda v, k: _build(PolicyConfig, v, k), PolicyConfig)
    map: MapConfig = _setting(None, lambda v, k: _build(MapConfig, v, k), MapConfig)
    telemetry: TelemetryConfig = _setting(None, lambda v, k: _build(TelemetryConfig, v, k), TelemetryConfig)
    logging: LoggingConfig = _setting(None, lambda v, k: _build(LoggingConfig, v, k), LoggingConfig)
    sensors: SensorsConfig = _setting(None, _sensors, SensorsConfig)
    mapping: MappingConfig = _setting(None, lambda v, k: _build(MappingConfig, v, k), MappingConfig)
    unseen_space: UnseenSpaceConfig = _setting(None, lambda v, k: _build(UnseenSpaceConfig, v, k), UnseenSpaceConfig)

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
    names = [g.name for g in cfg.ground_stations]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(f"ground_stations[{i}].name", f"{n!r} is invalid: must be unique "
                                                            f"(ground_stations[{names.index(n)}] has it too)")
    if cfg.companion.component_id == cfg.vehicle.autopilot_component_id:
        raise ConfigError("companion.component_id",
                          f"{cfg.companion.component_id!r} is invalid: must differ from "
                          "vehicle.autopilot_component_id (both share vehicle.system_id)")

    links = [("vehicle.url", cfg.vehicle.url)] + [
        (f"ground_stations[{i}].url", g.url) for i, g in enumerate(cfg.ground_stations)]
    for i, (key, url) in enumerate(links):
        for other_key, other in links[:i]:
            if url.listens and other.listens and url.port == other.port and (
                    url.host == other.host or _is_wildcard(url.host) or _is_wildcard(other.host)):
                raise ConfigError(key, f"{str(url)!r} is invalid: {other_key} ({other}) already listens on "
                                       f"port {url.port} there")
            if url == other:
                raise ConfigError(key, f"{str(url)!r} is invalid: {other_key} is the same link "
                                       "(every message would be sent twice)")
            if url.kind == "serial" and other.kind == "serial" and url.device == other.device:
                raise ConfigError(key, f"{str(url)!r} is invalid: {other_key} already uses {url.device}")
        # A client link aimed at one of our own listening sockets would feed our output back to us.
        if url.kind == "udpout":
            for other_key, other in links:
                if other.listens and other.port == url.port and (
                        other.host == url.host or (_is_wildcard(other.host) and _is_loopback(url.host))):
                    raise ConfigError(key, f"{str(url)!r} is invalid: it sends to this daemon's own "
                                           f"{other_key} ({other}), a routing loop")

    if cfg.map.source == "ply" and cfg.map.ply_path is None:
        raise ConfigError("map.ply_path", "None is invalid: must be a PLY file path when map.source is ply")
    c = cfg.control
    tick_s = 1.0 / c.safety_tick_hz
    if c.odometry_timeout_s < 2 * tick_s:
        raise ConfigError("control.odometry_timeout_s",
                          f"{c.odometry_timeout_s!r} is invalid: must be >= two safety ticks "
                          f"({2 * tick_s:g} s at control.safety_tick_hz={c.safety_tick_hz:g})")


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


def config_from_dict(d: Any) -> DaemonConfig:
    """Validate a parsed YAML document (a mapping of sections) into a DaemonConfig."""
    d = _mapping(d, "", DaemonConfig)
    values = {f.name: f.metadata["check"](d[f.name], f.name) for f in dataclasses.fields(DaemonConfig) if f.name in d}
    return DaemonConfig(**values)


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
