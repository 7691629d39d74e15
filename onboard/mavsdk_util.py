"""Small MAVSDK helpers both MAVSDK users share (the backend's driver and ``--check``)."""

from __future__ import annotations

import logging
from typing import Any


def mavsdk_url(conn: str) -> str:
    """A pymavlink connection string as MAVSDK's (``udpout:H:P`` -> ``udpout://H:P``, ...).

    Serial ports: ``/dev/ttyUSB0:57600`` or ``/dev/ttyUSB0,57600`` -> ``serial:///dev/ttyUSB0:57600``.
    """
    if "://" in conn:
        return conn
    for pym, sdk in (("udpout:", "udpout://"), ("udpin:", "udpin://"), ("udp:", "udpin://"),
                     ("tcpin:", "tcpin://"), ("tcp:", "tcpout://")):
        if conn.startswith(pym):
            return sdk + conn[len(pym):]
    dev, _, baud = conn.replace(",", ":").rpartition(":")
    if dev and baud.isdigit():
        return f"serial://{dev}:{baud}"
    return f"serial://{conn}:57600"


_mavsdk_log = logging.getLogger("mavsdk")


def route_mavsdk_logs() -> None:
    """MAVSDK's own log lines into Python's logging (logger ``mavsdk``), instead of coloured
    lines on stdout."""
    from mavsdk import LogLevel, log_subscribe

    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO,
              LogLevel.WARN: logging.WARNING, LogLevel.ERROR: logging.ERROR}

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        _mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True   # (handled: not printed again)

    log_subscribe(handler)
