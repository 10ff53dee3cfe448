"""MAVLink link addresses in pymavlink's notation: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT,
serial:/dev/DEVICE:BAUD (README and config/default.yaml, "Link URLs")."""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from typing import Any


def _invalid(value: Any, allowed: str) -> ValueError:
    return ValueError(f"{value!r} is invalid: must be {allowed}")


LINK_KINDS = ("udpin", "udpout", "tcp", "serial")
SERIAL_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600,
                1000000, 1500000, 2000000, 3000000)
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_URL_FORMS = {"udpin": "udpin:HOST:PORT (listen)", "udpout": "udpout:HOST:PORT (send to)",
              "tcp": "tcp:HOST:PORT (connect to)", "serial": "serial:/dev/DEVICE:BAUD"}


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
    def parse(text: Any, kinds: tuple[str, ...] = LINK_KINDS) -> LinkUrl:
        """Parse 'kind:...'; raise ValueError saying what is allowed unless it is one of `kinds`."""
        forms = ", ".join(_URL_FORMS[k] for k in kinds)
        if not isinstance(text, str):
            raise _invalid(text, f"a string, one of {forms}")
        kind, sep, rest = text.strip().partition(":")
        if not sep or kind not in kinds:
            raise _invalid(text, f"one of {forms}")
        if kind == "serial":
            device, sep, baud_text = rest.rpartition(":")
            if not sep or not device.startswith("/dev/") or len(device) <= len("/dev/") or " " in device:
                raise _invalid(text, "serial:/dev/DEVICE:BAUD, e.g. serial:/dev/ttyACM0:921600")
            if not baud_text.isdigit() or int(baud_text) not in SERIAL_BAUDS:
                raise _invalid(text, f"serial:/dev/DEVICE:BAUD with BAUD one of {SERIAL_BAUDS}")
            return LinkUrl(kind, device=device, baud=int(baud_text))
        host, sep, port_text = rest.rpartition(":")
        if host.startswith("[") and host.endswith("]"):
            try:
                host = str(ipaddress.IPv6Address(host[1:-1]))
            except ValueError:
                raise _invalid(text, f"{kind}:HOST:PORT with a valid IPv6 address in brackets") from None
        elif not sep or not (_ip(host) or _HOSTNAME.match(host)):
            raise _invalid(text, f"{kind}:HOST:PORT with HOST an IPv4 address, [IPv6] or a hostname")
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise _invalid(text, f"{kind}:HOST:PORT with PORT in 1..65535")
        if kind != "udpin" and _is_wildcard(host):
            raise _invalid(text, f"{kind}:HOST:PORT with a real HOST to reach ({host} only makes sense "
                                      "to listen on: udpin)")
        return LinkUrl(kind, host=host, port=int(port_text))

    @property
    def listens(self) -> bool:
        """True when the link binds a local port (and so can collide with another link)."""
        return self.kind == "udpin"

    def clash(self, other: LinkUrl) -> str | None:
        """Why this link and `other` cannot both be open (words to follow the other's name), or None."""
        if self.listens and other.listens and self.port == other.port and (
                self.host == other.host or _is_wildcard(self.host) or _is_wildcard(other.host)):
            return f"({other}) already listens on port {self.port} there"
        if self == other:
            return "is the same link (every message would be sent twice)"
        if self.kind == "serial" and other.kind == "serial" and self.device == other.device:
            return f"already uses {self.device}"
        return None

    def sends_to(self, other: LinkUrl) -> bool:
        """True when this link sends into `other`'s listening socket on this machine: our own output fed back."""
        return self.kind == "udpout" and other.listens and other.port == self.port and (
            other.host == self.host or (_is_wildcard(other.host) and _is_loopback(self.host)))

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


def _ip(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        return None


def _is_wildcard(host: str) -> bool:
    return host in ("0.0.0.0", "::")


def _is_loopback(host: str) -> bool:
    return host == "localhost" or bool(_ip(host) and _ip(host).is_loopback)
