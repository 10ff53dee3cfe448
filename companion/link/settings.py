"""The link room's settings: the vehicle and ground-station links, their MAVLink 2 signing, the companion's
MAVLink identity (config sections vehicle, ground_stations, companion)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, PlainValidator

from companion.link.signing import key_from_file, key_from_hex, key_from_passphrase
from companion.link.url import LINK_KINDS, LinkUrl
from companion.service.settings import (ConfigError, Int, OptionalPath, Real, Section, Str, checked, integer, num,
                                        path_or_none, section)


def link_url(*kinds: str) -> PlainValidator:
    """A LinkUrl field of one of `kinds` (null passes: the field's type says whether it may be null)."""
    return PlainValidator(lambda v: v if isinstance(v, LinkUrl) or v is None else LinkUrl.parse(v, kinds))


#: Messages an endpoint may accept without a signature: telemetry radios inject them unsigned (the
#: MAVLink signing spec suggests RADIO_STATUS), and none of them can command the vehicle.
UNSIGNED_ACCEPTABLE = ("RADIO_STATUS", "RADIO")
KEY_SOURCES = ("key_hex", "key_file", "passphrase")


def _key_hex(v):
    if not isinstance(v, str):
        raise ValueError(f"must be null or a quoted string of 64 hex characters, got a {type(v).__name__} "
                         "(quote the key: YAML reads an all-digit key as a number)")
    key_from_hex(v)
    return v.lower()


def _passphrase(v):
    if not isinstance(v, str) or not v:  # the message never shows the value: it is the secret
        raise ValueError(f"must be null or a non-empty quoted string, got a {type(v).__name__}"
                         + (" (empty)" if v == "" else ""))
    return v


def _key_file(v):
    return v if path_or_none(v) is not None and key_from_file(v) else None


def _unsigned_names(v):
    names = v if isinstance(v, (list, tuple)) and all(isinstance(n, str) for n in v) else None
    forged = [n for n in names or () if n not in UNSIGNED_ACCEPTABLE]
    if names is None or forged:
        raise ValueError(f"{v!r} is invalid: must be a list of message names, each one of "
                         + ", ".join(UNSIGNED_ACCEPTABLE) + " (or [] for none)"
                         + (f"; {forged[0]} could be forged by anyone on the link" if forged else ""))
    return tuple(dict.fromkeys(names))


@section
class SigningConfig:
    """MAVLink 2 signing on one endpoint; off unless exactly one key source is set.

    key_hex (64 hex characters), key_file (a file holding 64 hex characters or 32 raw bytes) or
    passphrase (hashed with SHA-256 into the key, as QGroundControl and MAVProxy do). link_id: the
    link id of the frames the daemon signs on this endpoint. accept_unsigned: messages accepted
    without a signature (see UNSIGNED_ACCEPTABLE). The secret is never printed (repr=False).
    """

    key_hex: Annotated[str | None, checked(_key_hex, "null or a quoted string of 64 hex characters")] = \
        Field(None, repr=False)
    key_file: Annotated[str | None, checked(_key_file, "null or a file path")] = None
    passphrase: Annotated[str | None, checked(_passphrase, "null or a non-empty quoted string")] = \
        Field(None, repr=False)
    link_id: Int = integer(200, 0, 255)
    accept_unsigned: Annotated[tuple[str, ...], PlainValidator(_unsigned_names)] = ("RADIO_STATUS",)

    @property
    def enabled(self) -> bool:
        return self.key_source is not None

    @property
    def key_source(self) -> str | None:
        return next((k for k in KEY_SOURCES if getattr(self, k) is not None), None)

    def secret_key(self, key: str = "signing") -> bytes | None:
        """The 32-byte key (None when signing is off); reads key_file now. Raises ConfigError naming `key`."""
        try:
            if self.key_hex is not None:
                return bytes.fromhex(self.key_hex)
            if self.key_file is not None:
                return key_from_file(self.key_file)
        except ValueError as exc:
            raise ConfigError(f"{key}.key_file", str(exc)) from exc
        return None if self.passphrase is None else key_from_passphrase(self.passphrase)

    def describe(self) -> str:
        """'unsigned' or 'signed (passphrase, link id 200, unsigned accepted: RADIO_STATUS)': no secret."""
        if not self.enabled:
            return "unsigned"
        return (f"signed ({self.key_source.replace('_', ' ')}, link id {self.link_id}, unsigned accepted: "
                f"{', '.join(self.accept_unsigned) or 'nothing'})")


@section
class VehicleConfig:
    """The link to the autopilot and who it is."""

    url: Annotated[LinkUrl, link_url(*LINK_KINDS)] = LinkUrl("udpin", "0.0.0.0", 14540)
    system_id: Int = integer(1, 1, 255)
    autopilot_component_id: Int = integer(1, 1, 255)
    signing: Section[SigningConfig] = Field(default_factory=SigningConfig)


@section
class GroundStationConfig:
    """One ground-station / teleop endpoint, with its MAVLink 2 signing (off by default)."""

    name: Annotated[Str, Field(pattern=r"^[A-Za-z0-9_-]{1,32}$", description=(
        "1-32 characters of A-Z a-z 0-9 _ - (it names the link in logs)"))] = "gcs"
    url: Annotated[LinkUrl, link_url("udpin", "udpout", "tcp")] = LinkUrl("udpin", "0.0.0.0", 14550)
    signing: Section[SigningConfig] = Field(default_factory=SigningConfig)


def named_stations(v):
    for i, item in enumerate(v if isinstance(v, list) else ()):
        for required in ("name", "url"):
            if isinstance(item, dict) and required not in item:
                raise ConfigError(f"[{i}].{required}", "is required for every ground station")
    return v


@section
class CompanionConfig:
    """This daemon as a MAVLink component (same system id as the vehicle)."""

    component_id: Int = integer(191, 1, 255)
    heartbeat_hz: Real = num(1.0, 0.0, 10.0, lo_open=True, unit="Hz")
    signing_timestamp_path: OptionalPath = None
