"""The ground station's MAVLink 2 endpoints: :class:`onboard.mavio.MavPort` s, sans-IO.

Each agent port of the station is a ``MavPort`` (the project's one framing path, with MAVLink 2
signing applied to whole frames), made by :func:`gcs_port`: ``feed`` takes received bytes and
the time and returns the decoded messages, ``send`` packs a message into the outgoing queue,
``take`` empties it.  The caller (the ground-station service, driven by a real-time or a
simulated runtime) moves the bytes.

Parsing never raises.  Line noise, bad checksums, impossible headers and frames of message ids
the dialect does not know are counted, and the search for the next frame resumes at the byte
after a false start marker, so noise costs only itself (see :class:`onboard.mavio.Framer`).

With a key, MAVLink 2 signing: every frame sent is signed with this port's ``link_id`` and a
timestamp that follows ``epoch_s + now`` (10 us units since 2015-01-01, never running back),
and only whole frames with a valid signature and a fresh timestamp are accepted; unsigned,
badly signed and replayed frames are counted as rejected, and a forged frame cannot move a
stream's timestamp (:func:`onboard.signing.apply_signing`).

Tlog: every frame in (accepted or refused by signing) and out goes to the port's frame sink,
which the runtime makes and owns (``groundstation.station_files``).

:func:`port_counters` is the station's view of one port (its status file's ``links``).
"""

from __future__ import annotations

from onboard.mavio import MAX_STREAMS, FrameSink, MavPort
from onboard.signing import KEY_LEN, SIGNING_EPOCH_UNIX, Signing
from onboard.signing import timestamp as signing_timestamp

__all__ = ["KEY_LEN", "MAX_STREAMS", "SIGNING_EPOCH_UNIX", "gcs_port", "port_counters",
           "signing_timestamp"]


def gcs_port(sysid: int = 255, compid: int = 190, key: bytes | None = None, link_id: int = 0,
             tlog: FrameSink | None = None, epoch_s: float = 0.0) -> MavPort:
    """One endpoint of the station (``sysid``/``compid``) on one byte stream; with ``key``,
    signed with ``link_id`` (ValueError for a key that is not :data:`KEY_LEN` bytes or a link
    id that is not a byte)."""
    return MavPort(sysid, compid, tlog=tlog,
                   signing=Signing(bytes(key), link_id) if key is not None else None,
                   epoch_s=epoch_s)


def port_counters(port: MavPort) -> dict[str, int]:
    """What one port has seen and sent (a fresh dict): ``frames_in`` (accepted messages),
    ``frames_out``, ``bytes_in``, ``bytes_out``, ``bad_data`` (noise runs, bad checksums,
    impossible headers), ``unknown`` (message ids outside the dialect), ``unsigned_rejected``
    and ``bad_signature`` (signing: no signature, or a wrong or replayed one), ``tlog_errors``
    (what its tlog could not write, if the sink counts it)."""
    f = port.framer
    return {"frames_in": port.received, "frames_out": port.sent, "bytes_in": port.bytes_in,
            "bytes_out": port.bytes_out, "bad_data": f.noise + f.undecodable,
            "unknown": f.unknown, "unsigned_rejected": port.sig.unsigned_rejected,
            "bad_signature": port.sig.bad_signature,
            "tlog_errors": int(getattr(port.tlog, "errors", 0))}
