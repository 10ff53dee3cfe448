"""The daemon config: default.yaml documents exactly the dataclasses, every bad value names its key."""

import dataclasses
from pathlib import Path

import pytest
import yaml

from companion.cli import main
from companion.config import (
    ConfigError,
    DaemonConfig,
    GroundStationConfig,
    LinkUrl,
    config_from_dict,
    load_config,
)
from filter import FilterConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
EXAMPLES = ("serial-px4.yaml", "udp-sitl.yaml", "ground-station.yaml")
KEY = "0123456789abcdef" * 4


def _error(d) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        config_from_dict(d)
    return info.value


# --- default.yaml and the examples


def _fields_tree(section):
    """{field: subtree or None} of a config section (an instance), lists of sections as their item's tree."""
    tree = {}
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
            tree[f.name] = [_fields_tree(value[0])]
        elif dataclasses.is_dataclass(value) and not isinstance(value, (FilterConfig, LinkUrl)):
            tree[f.name] = _fields_tree(value)
        elif isinstance(value, FilterConfig):
            tree[f.name] = {g.name: None for g in dataclasses.fields(FilterConfig)}
        else:
            tree[f.name] = None
    return tree


def _yaml_tree(doc):
    if isinstance(doc, dict):
        return {k: (_yaml_tree(v) if isinstance(v, dict) or (isinstance(v, list) and v and isinstance(v[0], dict))
                    else None)
                for k, v in doc.items()}
    return [_yaml_tree(item) for item in doc]


def test_default_yaml_documents_exactly_the_dataclass_fields():
    doc = yaml.safe_load((CONFIG_DIR / "default.yaml").read_text())
    assert _yaml_tree(doc) == _fields_tree(DaemonConfig.defaults())


def test_default_yaml_loads_to_the_built_in_defaults():
    assert load_config(CONFIG_DIR / "default.yaml") == DaemonConfig.defaults()
    assert config_from_dict({}) == DaemonConfig.defaults()


def test_default_yaml_comments_every_key():
    lines = (CONFIG_DIR / "default.yaml").read_text().splitlines()
    for i, line in enumerate(lines):
        stripped = line.strip().lstrip("- ")
        if stripped and not stripped.startswith("#") and ":" in stripped and line.startswith("  "):
            above = lines[i - 1].strip().lstrip("- ")
            assert above.startswith("#") or lines[i - 1].strip() == "-", f"undocumented key: {line!r}"


def test_defaults_follow_the_spec():
    d = DaemonConfig.defaults()
    assert d.vehicle.url == LinkUrl("udpin", "0.0.0.0", 14540)
    assert (d.vehicle.system_id, d.vehicle.autopilot_component_id) == (1, 1)
    assert d.ground_stations == (GroundStationConfig("gcs", LinkUrl("udpin", "0.0.0.0", 14550)),)
    assert not d.ground_stations[0].signing.enabled and not d.vehicle.signing.enabled and not d.signing_enabled
    assert (d.companion.component_id, d.companion.heartbeat_hz) == (191, 1.0)
    assert d.filter == FilterConfig()
    assert d.control.safety_tick_hz == 50 and d.control.enabled
    assert (d.control.odometry_timeout_s, d.control.setpoint_timeout_s, d.control.brake_hover_s) == (0.2, 0.5, 1.5)
    assert d.policy.global_setpoints == "convert" and d.policy.land_and_takeoff_commands == "pass"
    assert d.policy.velocity_setpoints == "convert" and d.policy.manual_control == "refuse"
    assert (d.map.source, d.map.scene, d.map.ply_path) == ("scene", "room", None)
    assert (d.telemetry.rate_hz, d.telemetry.tlog_path, d.logging.level) == (4.0, None, "info")


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_deployment_loads(name):
    cfg = load_config(CONFIG_DIR / name)
    assert cfg != DaemonConfig.defaults()
    assert cfg.control.enabled


def test_serial_example_talks_to_px4_over_serial_and_sitl_example_over_udp():
    serial = load_config(CONFIG_DIR / "serial-px4.yaml").vehicle.url
    assert (serial.kind, serial.device, serial.baud) == ("serial", "/dev/ttyACM0", 921600)
    sitl = load_config(CONFIG_DIR / "udp-sitl.yaml").vehicle.url
    assert (sitl.kind, sitl.host, sitl.port) == ("udpin", "127.0.0.1", 14540)


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DaemonConfig.defaults().control.safety_tick_hz = 10


# --- values


def test_safety_tick_below_50_hz_names_key_value_and_bound():
    msg = str(_error({"control": {"safety_tick_hz": 20}}))
    assert "control.safety_tick_hz" in msg and "20" in msg and ">= 50" in msg


def test_typo_in_a_key_is_an_error_with_a_suggestion():
    e = _error({"control": {"safty_tick_hz": 60}})
    assert e.key == "control.safty_tick_hz" and "unknown key" in str(e) and "'safety_tick_hz'" in str(e)
    assert _error({"controls": {}}).key == "controls"
    assert _error({"ground_stations": [{"name": "a", "url": "udpin:0.0.0.0:1", "signing_key": KEY}]}).key == \
        "ground_stations[0].signing_key"
    assert _error({"vehicle": {"signing": {"key": KEY}}}).key == "vehicle.signing.key"


@pytest.mark.parametrize("value", [float("nan"), float("inf"), True, "1.0", None, [1.0]])
def test_numbers_must_be_finite_numbers(value):
    e = _error({"companion": {"heartbeat_hz": value}})
    assert e.key == "companion.heartbeat_hz" and "finite number" in str(e)


@pytest.mark.parametrize("section,key,value", [
    ("vehicle", "system_id", 0), ("vehicle", "system_id", 256), ("vehicle", "system_id", 1.0),
    ("companion", "component_id", True), ("control", "enabled", "yes please"),
    ("control", "setpoint_timeout_s", 0), ("control", "brake_hover_s", -0.1),
    ("control", "brake_gain_per_s", 0.0), ("map", "source", "file"), ("map", "confidence_scale", 0),
    ("telemetry", "rate_hz", -1), ("logging", "level", "verbose"), ("policy", "manual_control", "convert"),
    ("policy", "velocity_setpoints", "pass"), ("policy", "land_and_takeoff_commands", "convert"),
    ("policy", "global_setpoints", "pass"),
])
def test_bad_value_names_its_key_path(section, key, value):
    e = _error({section: {key: value}})
    assert e.key == f"{section}.{key}"
    assert repr(value) in str(e) and "must be" in str(e)


def test_ints_are_floats_where_floats_are_meant():
    cfg = config_from_dict({"control": {"safety_tick_hz": 100}, "filter": {"alpha": 2}})
    assert cfg.control.safety_tick_hz == 100.0 and isinstance(cfg.control.safety_tick_hz, float)
    assert isinstance(cfg.filter.alpha, float)


def test_yaml_1_2_floats_and_duplicate_keys(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("filter:\n  slack_penalty: 1e5\n")
    assert load_config(p).filter.slack_penalty == 1e5
    p.write_text("control:\n  enabled: true\n  enabled: false\n")
    with pytest.raises(ConfigError, match=r"'enabled' is given twice \(lines 2 and 3\)"):
        load_config(p)


# --- filter section


def test_filter_section_builds_the_filter_config():
    cfg = config_from_dict({"filter": {"variant": "ball", "robot_semi_axes_m": [0.3, 0.3, 0.1],
                                       "max_refinements": 5, "brake_gain_per_s": 4}})
    assert cfg.filter == FilterConfig(variant="ball", robot_semi_axes_m=(0.3, 0.3, 0.1), max_refinements=5,
                                      brake_gain_per_s=4.0)


@pytest.mark.parametrize("key,value,allowed", [
    ("alpha", -1.0, "> 0"), ("variant", "fast", "safer_splat"), ("max_refinements", 0, ">= 1"),
    ("min_opacity", 1.5, "[0, 1]"), ("robot_semi_axes_m", [1.0, 0.0, 1.0], "3 numbers > 0"),
    ("robot_radius_m", -0.1, ">= 0"),
])
def test_filter_config_error_becomes_a_config_error_naming_the_field(key, value, allowed):
    e = _error({"filter": {key: value}})
    assert e.key == f"filter.{key}" and allowed in str(e) and "FilterConfig." not in str(e)


def test_filter_type_errors_are_caught_before_filter_config():
    assert "an integer" in str(_error({"filter": {"eval_batch": 10.5}}))
    assert "3 finite numbers" in str(_error({"filter": {"robot_semi_axes_m": [1, 2]}}))
    assert _error({"filter": {"alhpa": 1}}).key == "filter.alhpa"


# --- links


@pytest.mark.parametrize("text,expected", [
    ("udpin:0.0.0.0:14540", LinkUrl("udpin", "0.0.0.0", 14540)),
    ("udpout:192.168.1.20:14550", LinkUrl("udpout", "192.168.1.20", 14550)),
    ("tcp:gcs.local:5760", LinkUrl("tcp", "gcs.local", 5760)),
    ("udpin:[::]:14550", LinkUrl("udpin", "::", 14550)),
    ("serial:/dev/ttyACM0:921600", LinkUrl("serial", device="/dev/ttyACM0", baud=921600)),
    ("serial:/dev/serial/by-id/usb-3D_Robotics_PX4_FMU-if00:57600",
     LinkUrl("serial", device="/dev/serial/by-id/usb-3D_Robotics_PX4_FMU-if00", baud=57600)),
])
def test_link_url_parses_and_prints_back(text, expected):
    url = LinkUrl.parse(text)
    assert url == expected and str(url) == text


@pytest.mark.parametrize("text", [
    "udp:0.0.0.0:14540", "udpin:0.0.0.0", "udpin:0.0.0.0:0", "udpin:0.0.0.0:70000", "udpin:0.0.0.0:port",
    "udpin:bad host:14540", "udpout:0.0.0.0:14550", "serial:/dev/ttyACM0", "serial:/dev/ttyACM0:92160",
    "serial:ttyACM0:57600", "udpin:[zz]:14550", 14540, "",
])
def test_bad_link_url_is_rejected_with_the_forms_allowed(text):
    e = _error({"vehicle": {"url": text}})
    assert e.key == "vehicle.url" and "must be" in str(e)


def test_ground_station_cannot_use_serial():
    e = _error({"ground_stations": [{"name": "g", "url": "serial:/dev/ttyUSB0:57600"}]})
    assert e.key == "ground_stations[0].url" and "serial" not in str(e).split("must be")[1]


# --- ground stations and cross-field rules


def test_ground_stations_need_unique_names_and_a_name_and_url():
    e = _error({"ground_stations": [{"name": "a", "url": "udpin:0.0.0.0:1"}, {"name": "a", "url": "udpin:0.0.0.0:2"}]})
    assert e.key == "ground_stations[1].name" and "unique" in str(e)
    assert _error({"ground_stations": [{"url": "udpin:0.0.0.0:1"}]}).key == "ground_stations[0].name"
    assert _error({"ground_stations": []}).key == "ground_stations"
    assert _error({"ground_stations": {"name": "a"}}).key == "ground_stations"


@pytest.mark.parametrize("vehicle,gcs", [
    ("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550"),
    ("udpin:127.0.0.1:14550", "udpin:0.0.0.0:14550"),
    ("udpin:0.0.0.0:14550", "udpin:192.168.1.2:14550"),
])
def test_vehicle_and_gcs_cannot_listen_on_the_same_port(vehicle, gcs):
    e = _error({"vehicle": {"url": vehicle}, "ground_stations": [{"name": "g", "url": gcs}]})
    assert e.key == "ground_stations[0].url" and "already listens" in str(e)


def test_listening_on_the_same_port_of_different_hosts_is_allowed():
    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14550"},
                            "ground_stations": [{"name": "g", "url": "udpin:192.168.1.2:14550"}]})
    assert cfg.ground_stations[0].url.port == cfg.vehicle.url.port


def test_sending_to_our_own_listening_port_is_a_routing_loop():
    e = _error({"ground_stations": [{"name": "g", "url": "udpout:127.0.0.1:14540"}]})
    assert e.key == "ground_stations[0].url" and "loop" in str(e)


def test_the_same_link_twice_is_an_error():
    gcs = [{"name": "a", "url": "udpout:10.0.0.2:14550"}, {"name": "b", "url": "udpout:10.0.0.2:14550"}]
    assert "twice" in str(_error({"ground_stations": gcs}))


def test_companion_component_id_must_differ_from_the_autopilot():
    assert _error({"companion": {"component_id": 1}}).key == "companion.component_id"


def test_ply_source_needs_a_path_and_scene_must_exist():
    assert _error({"map": {"source": "ply"}}).key == "map.ply_path"
    assert config_from_dict({"map": {"source": "ply", "ply_path": "/m.ply"}}).map.ply_path == "/m.ply"
    e = _error({"map": {"scene": "kitchen"}})
    assert e.key == "map.scene" and "room" in str(e)


def test_odometry_timeout_must_cover_two_safety_ticks():
    e = _error({"control": {"odometry_timeout_s": 0.03}})
    assert e.key == "control.odometry_timeout_s" and "0.04" in str(e)
    assert config_from_dict({"control": {"odometry_timeout_s": 0.03, "safety_tick_hz": 100}})


# --- signing keys


def _gcs_signing(signing) -> dict:
    return {"ground_stations": [{"name": "g", "url": "udpin:0.0.0.0:1", "signing": signing}]}


def test_signing_key_is_parsed_and_never_shown():
    cfg = config_from_dict(_gcs_signing({"key_hex": KEY.upper()}))
    s = cfg.ground_stations[0].signing
    assert s.enabled and s.key_source == "key_hex" and s.secret_key() == bytes.fromhex(KEY)
    assert (s.link_id, s.accept_unsigned) == (200, ("RADIO_STATUS",))
    assert KEY not in repr(cfg) and KEY.upper() not in repr(cfg) and KEY not in "\n".join(cfg.summary())
    assert "signed (key hex, link id 200, unsigned accepted: RADIO_STATUS)" in "\n".join(cfg.summary())
    bad = KEY[:-1] + "g"
    e = _error(_gcs_signing({"key_hex": bad}))
    assert e.key == "ground_stations[0].signing.key_hex" and bad not in str(e) and "64 hex" in str(e)


def test_passphrase_becomes_the_sha256_key_qgroundcontrol_and_mavproxy_derive():
    import hashlib

    cfg = config_from_dict({"vehicle": {"signing": {"passphrase": "correct horse battery staple"}}})
    assert cfg.vehicle.signing.secret_key() == hashlib.sha256(b"correct horse battery staple").digest()
    assert "correct horse" not in repr(cfg) and "correct horse" not in "\n".join(cfg.summary())
    assert cfg.signing_enabled and "signing timestamps: not persisted" in "\n".join(cfg.summary())


@pytest.mark.parametrize("content", [KEY.encode() + b"\n", bytes(range(1, 33))])
def test_key_file_holds_hex_or_32_raw_bytes(tmp_path, content):
    path = tmp_path / "gcs.key"
    path.write_bytes(content)
    path.chmod(0o600)
    s = config_from_dict(_gcs_signing({"key_file": str(path)})).ground_stations[0].signing
    assert s.secret_key() == (bytes.fromhex(KEY) if len(content) > 32 else content)


def test_key_file_that_is_missing_malformed_or_world_readable_names_the_key(tmp_path):
    path = tmp_path / "gcs.key"
    e = _error(_gcs_signing({"key_file": str(path)}))
    assert e.key == "ground_stations[0].signing.key_file" and "cannot read" in str(e)
    path.write_text("not a key\n")
    path.chmod(0o600)
    assert "64 hex" in str(_error(_gcs_signing({"key_file": str(path)})))
    path.write_text(KEY)
    path.chmod(0o644)
    e = _error(_gcs_signing({"key_file": str(path)}))
    assert "readable by every user" in str(e) and KEY not in str(e)


@pytest.mark.parametrize("value", [KEY[:62], 1234, "0" * 64])
def test_bad_signing_keys(value):
    e = _error(_gcs_signing({"key_hex": value}))
    assert e.key == "ground_stations[0].signing.key_hex"


@pytest.mark.parametrize("value", [12345678, "", ["secret"]])
def test_a_bad_passphrase_is_refused_without_showing_it(value):
    e = _error(_gcs_signing({"passphrase": value}))
    assert e.key == "ground_stations[0].signing.passphrase" and "non-empty quoted string" in str(e)
    assert "12345678" not in str(e) and "secret" not in str(e)


def test_only_one_key_source_per_endpoint():
    e = _error(_gcs_signing({"key_hex": KEY, "passphrase": "also"}))
    assert e.key == "ground_stations[0].signing.passphrase" and "one key source" in str(e)


@pytest.mark.parametrize("value", [["COMMAND_LONG"], ["HEARTBEAT"], "RADIO_STATUS", [1]])
def test_only_radio_messages_may_be_accepted_unsigned(value):
    e = _error(_gcs_signing({"passphrase": "p", "accept_unsigned": value}))
    assert e.key == "ground_stations[0].signing.accept_unsigned" and "RADIO_STATUS" in str(e)
    assert config_from_dict(_gcs_signing({"passphrase": "p", "accept_unsigned": []})).ground_stations[0] \
        .signing.accept_unsigned == ()


def test_link_id_is_a_byte():
    assert _error(_gcs_signing({"passphrase": "p", "link_id": 256})).key == "ground_stations[0].signing.link_id"
    assert config_from_dict(_gcs_signing({"link_id": 0})).ground_stations[0].signing.link_id == 0


# --- the words of an error come from the field's declaration


def _bounded_fields(section, path=""):
    """(key path, bound kind, bound) of every number and integer with a declared limit, through the nested
    sections (the first ground station for the list)."""
    for name, info in type(section).__pydantic_fields__.items():
        value, key = getattr(section, name), f"{path}{name}"
        if isinstance(value, tuple) and value and dataclasses.is_dataclass(value[0]):
            yield from _bounded_fields(value[0], f"{key}[0].")
        elif hasattr(type(value), "__pydantic_fields__"):
            yield from _bounded_fields(value, f"{key}.")
        for m in info.metadata:
            for kind in ("ge", "gt", "le"):
                if getattr(m, kind, None) is not None and type(m).__name__.lower() == kind:
                    yield key, kind, getattr(m, kind)


BOUNDED = sorted(set(_bounded_fields(DaemonConfig.defaults())))


def _nested(key: str, value):
    """{"a": {"b": value}} from "a.b"; "ground_stations[0].x" gives a named station with x."""
    head, _, rest = key.partition(".")
    if head == "ground_stations[0]":
        return {"ground_stations": [{"name": "g", "url": "udpin:0.0.0.0:14551", **_nested(rest, value)}]}
    return {head: _nested(rest, value)} if rest else {head: value}


def test_every_declared_limit_is_found():
    assert len(BOUNDED) > 100 and ("control.safety_tick_hz", "ge", 50.0) in BOUNDED
    assert ("ground_stations[0].signing.link_id", "le", 255) in BOUNDED


@pytest.mark.parametrize("key,kind,bound", BOUNDED)
def test_a_value_beyond_a_declared_limit_is_refused_in_words_naming_that_limit(key, kind, bound):
    beyond = {"ge": bound - 1, "gt": bound, "le": bound + 1}[kind]
    e = _error(_nested(key, beyond))
    assert e.key == key and str(e).startswith(f"{key}: {beyond!r} is invalid: must be "), str(e)
    if isinstance(bound, int):  # "an integer in 1..255", or "an integer >= 2" without an upper limit
        assert (f"in {bound}.." if kind == "ge" else f"..{bound}") in str(e) or f"integer >= {bound}" in str(e), str(e)
    else:  # "a finite number > 0 and <= 10 (Hz)"
        assert {"ge": ">= ", "gt": "> ", "le": "<= "}[kind] + f"{bound:g}" in str(e), str(e)


def test_error_words_for_types_items_and_unknown_keys_in_lists():
    e = _error({"control": {"brake_hover_s": "1.5"}})
    assert str(e) == "control.brake_hover_s: '1.5' is invalid: must be a finite number >= 0 and <= 30 (s)"
    e = _error({"vehicle": {"system_id": True}})
    assert str(e) == "vehicle.system_id: True is invalid: must be an integer in 1..255"
    e = _error({"sensors": {"depth": {"mount": {"t_cam_in_body_m": [0.0, "x", 0.0]}}}})
    assert str(e) == "sensors.depth.mount.t_cam_in_body_m: 'x' at [1] is invalid: must be a list of 3 finite numbers"
    e = _error({"ground_stations": [{"name": "a", "url": "udpin:0.0.0.0:1", "sgning": {}}]})
    assert str(e) == ("ground_stations[0].sgning: unknown key in ground_stations[0] (allowed: name, url, signing); "
                      "did you mean 'signing'?")
    e = _error({"telemetry": {"tlog_path": ""}})
    assert str(e) == "telemetry.tlog_path: '' is invalid: must be null or a file path"
    e = _error({"unseen_space": {"mode": "blocks"}})
    assert str(e) == "unseen_space.mode: 'blocks' is invalid: must be one of block, limit_speed, ignore"
    assert config_from_dict({"vehicle": {"signing": None}}).vehicle.signing == DaemonConfig.defaults().vehicle.signing


@pytest.mark.parametrize("doc,key,words", [
    ({5: {}}, "5", "unknown key in the config file (allowed: vehicle, "),
    ({"control": {7: 1}}, "control.7", "unknown key in control (allowed: enabled, "),
    ({"ground_stations": [{"name": "a", "url": "udpin:0.0.0.0:1", 7: 1}]}, "ground_stations[0].7",
     "unknown key in ground_stations[0] (allowed: name, url, signing)"),
    ({"ground_stations": [5]}, "ground_stations[0]", "must be a mapping of keys to values, got 5"),
    ({"sensors": {"camera": [1]}}, "sensors.camera", "must be a mapping of keys to values, got [1]"),
])
def test_keys_that_are_no_strings_and_sections_that_are_no_mappings_are_named(doc, key, words):
    e = _error(doc)
    assert e.key == key and words in str(e), str(e)


# --- files


def test_load_config_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    p = tmp_path / "c.yaml"
    p.write_text("control: {safety_tick_hz: [1\n")
    with pytest.raises(ConfigError, match=r"(?s)not valid YAML.*line 1"):
        load_config(p)
    p.write_text("")
    with pytest.raises(ConfigError, match="empty"):
        load_config(p)
    p.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping of section names"):
        load_config(p)
    p.write_text("control:\n  safety_tick_hz: 10\n")
    with pytest.raises(ConfigError) as info:
        load_config(p)
    assert info.value.key == "control.safety_tick_hz" and str(info.value).startswith(f"{p}: control.safety_tick_hz:")


def test_empty_section_means_its_defaults(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("control:\nfilter:\n")
    assert load_config(p) == DaemonConfig.defaults()


# --- safer-splat check-config


def test_check_config_prints_ok_and_a_summary(capsys):
    assert main(["check-config", str(CONFIG_DIR / "serial-px4.yaml")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("ok") and "serial:/dev/ttyACM0:921600" in out and "safety tick 50 Hz" in out


def test_a_camera_without_a_depth_source_is_valid_but_check_config_says_the_map_cannot_grow(tmp_path, capsys):
    p = tmp_path / "c.yaml"
    p.write_text("map:\n  source: none\nsensors:\n  camera:\n    source: 0\n")
    assert main(["check-config", str(p)]) == 0  # a prior map with a camera is a set-up of its own: no error
    out = capsys.readouterr().out
    assert "depth off (no depth source: the camera alone cannot map, the map does not grow)" in out
    with_tof = config_from_dict({"sensors": {"camera": {"source": 0}, "depth": {"stream": "tcp:127.0.0.1:5600"}}})
    assert with_tof.sensors.has_depth and "cannot map" not in with_tof.sensors.describe()


def test_check_config_reports_a_bad_value_and_exits_2(tmp_path, capsys):
    p = tmp_path / "c.yaml"
    p.write_text("control:\n  safety_tick_hz: 20\n")
    assert main(["check-config", str(p)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "control.safety_tick_hz" in captured.err and "20" in captured.err


@pytest.mark.parametrize("content", [None, "vehicle: [\n", "\tvehicle: 1\n"])
def test_check_config_missing_or_broken_file_exits_2(tmp_path, capsys, content):
    p = tmp_path / "c.yaml"
    if content is not None:
        p.write_text(content)
    assert main(["check-config", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and ("cannot read" in err or "not valid YAML" in err)


def test_status_prints_the_signing_counters_of_signed_links(tmp_path, capsys):
    from companion.daemon import Daemon
    from companion.service.status_file import write_status

    cfg = config_from_dict({"vehicle": {"url": "udpin:127.0.0.1:14991"},
                            "ground_stations": [{"name": "wifi", "url": "udpin:127.0.0.1:14990",
                                                 "signing": {"passphrase": "p"}}]})
    path = tmp_path / "status.json"
    write_status(str(path), {"state": "idle", **Daemon(cfg, None).counters_snapshot()})
    assert main(["status", str(path)]) == 0
    out = capsys.readouterr().out
    assert "signing wifi: signed_rx=0" in out and "signature_errors=0" in out and "signing vehicle" not in out
