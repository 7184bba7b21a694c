"""Who can reach a published service: loopback addresses, and the warning when it is more.

Prometheus and the trainer's ``/metrics`` have no authentication: published on an address other
machines reach, they are readable by anyone there. ``apex-pong cluster up --publish-host`` and
``apex-pong train --metrics-host`` say so in one line.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Sequence

__all__ = ["exposure_warning", "is_loopback"]


def is_loopback(host: str) -> bool:
    """True if ``host`` (an address or a name) is only ever this machine's loopback (127.0.0.0/8,
    ``::1``, ``localhost``): what is bound there cannot be reached from other machines."""
    text = str(host).strip().strip("[]")
    if not text:
        return False
    try:
        return ipaddress.ip_address(text).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(text, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in infos)


def exposure_warning(setting: str, host: str, services: Sequence[str]) -> str | None:
    """The one-line warning (``warning: ...``, for the caller to prefix with its name) when
    ``host`` is not loopback: ``services`` ("Prometheus on port 9090 (no authentication)", ...)
    become reachable from other machines; None on loopback."""
    if is_loopback(host):
        return None
    return (
        f"warning: {setting}={host!r} is not a loopback address: other machines can reach "
        + ", ".join(services)
        + "; use 127.0.0.1 unless a firewall or a trusted network limits who can"
    )
