"""ArduPilot's own fence and GCS failsafe, set and read back (sans-IO).

:class:`ArdupilotSetup` is driven by the pymavlink backend (``onboard.autopilot``) on the
autopilot port before it arms, and by ``mavswarm agent --check`` over a pymavlink connection.
Its steps, each message retried until answered:

1. which GCS id parameter the autopilot has: ``MAV_GCS_SYSID`` (ArduCopter 4.7) or
   ``SYSID_MYGCS`` (older releases), read by name (an autopilot answers nothing for a name it
   lacks);
2. (``apply``) the fence uploaded (``onboard.mission_proto``: the widened workspace as one
   inclusion polygon);
3. (``apply``) the parameters set (``onboard.preflight.ardupilot_params``), each ``PARAM_SET``
   re-sent until its ``PARAM_VALUE`` comes back;
4. the fence downloaded again, and every parameter read back with ``PARAM_REQUEST_READ``
   (with ``extra``, the ones ``--check`` reports beside them).

It ends in :attr:`state` ``"done"`` with :attr:`rows` (``onboard.preflight.CheckRow``) and
:attr:`passed`.  A rejected upload (``MISSION_ACK`` with an error), a downloaded fence that
differs, a parameter that reads back otherwise than it was set (a refused ``PARAM_SET``) or
one that never answers each make a failing row that names it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.mission_proto import MAX_RETRIES, MissionClient, inclusion_polygon_items, polygons_of
from onboard.preflight import (
    GCS_SYSID_PARAMS,
    AutopilotSafety,
    CheckRow,
    ardupilot_params,
    fence_rows,
    param_rows,
)

M = mavlink2
__all__ = ["PARAM_TIMEOUT_S", "ArdupilotSetup", "ardupilot_table"]

#: A PARAM_SET or PARAM_REQUEST_READ unanswered this long is sent again (s).
PARAM_TIMEOUT_S = 1.0
#: Reads of a parameter the autopilot may not have (the GCS id's two names, ``extra``) are
#: tried this many times in all: it answers nothing for a name it lacks.
OPTIONAL_TRIES = 3


class ArdupilotSetup:
    """See the module docstring.  ``send(msg, now)`` queues a message to the autopilot
    ``target`` (system, component); ``own`` is the sender's (system, component);
    ``gcs_sysid`` the system id whose heartbeats keep the GCS failsafe from firing (the
    agent's)."""

    def __init__(self, send: Callable[[Any, float], None], target: tuple[int, int],
                 own: tuple[int, int], safety: AutopilotSafety,
                 fence: list[tuple[float, float]] | None, gcs_sysid: int, apply: bool = True,
                 extra: Iterable[str] = ()) -> None:
        self._send = send
        self.target = target
        self.safety = safety
        self.fence = fence if safety.fence else None
        self.gcs_sysid = gcs_sysid
        self.apply = apply
        self.extra = tuple(extra)
        self.mission = MissionClient(send, target, own)
        self.state = "idle"
        self.rows: list[CheckRow] = []
        self.passed = False
        self.gcs_param: str | None = None
        #: every PARAM_VALUE read in step 4 (None: never answered)
        self.got: dict[str, float | None] = {}
        #: what each PARAM_SET's answer said (None: never answered)
        self.echo: dict[str, float | None] = {}
        self.upload_error: str | None = None
        self.download: list[list[tuple[float, float]]] | None = None
        self.download_error: str | None = None
        self._todo: list[tuple[str, Any, int]] = []   # (name, message, tries allowed)
        self._msg: Any = None
        self._name = ""
        self._tries = 0
        self._allowed = 0
        self._due = math.inf

    @property
    def want(self) -> dict[str, tuple[str, float]]:
        """The parameters the agent sets, and their values."""
        return ardupilot_params(self.safety, self.gcs_sysid, self.gcs_param or GCS_SYSID_PARAMS[0],
                                polygon=self.fence is not None)

    @property
    def done(self) -> bool:
        """The table is complete."""
        return self.state == "done"

    def start(self, now: float) -> None:
        """Begin (again, after a failed attempt: everything is done afresh)."""
        self.rows, self.passed, self.got, self.echo = [], False, {}, {}
        self.upload_error = self.download_error = self.download = None
        self.state = "gcs_param"
        self._msg = None
        self._ask_gcs_param(now, first=True)

    def deadline(self) -> float:
        """When a message in flight is due again."""
        if self.state in ("upload", "download"):
            return self.mission.deadline()
        return self._due if self.state not in ("idle", "done") else math.inf

    def poll(self, now: float) -> None:
        """Re-send what is overdue; give up on it after its retries."""
        if self.state in ("upload", "download"):
            self.mission.poll(now)
            self._mission_progress(now)
        elif self.state not in ("idle", "done") and now >= self._due:
            if self._tries >= self._allowed:
                self._answered(None, now)
            elif self.state == "gcs_param":
                self._ask_gcs_param(now)
            else:
                self._tries += 1
                self._due = now + PARAM_TIMEOUT_S
                self._send(self._msg, now)

    def handle(self, m: Any, now: float) -> None:
        """Feed every message from the autopilot."""
        if self.state in ("idle", "done") or \
                (m.get_srcSystem(), m.get_srcComponent()) != self.target:
            return
        if self.state in ("upload", "download"):
            self.mission.handle(m, now)
            self._mission_progress(now)
            return
        if m.get_type() != "PARAM_VALUE":
            return
        name = m.param_id
        if self.state == "gcs_param" and name in GCS_SYSID_PARAMS:
            self.gcs_param = name
            self._after_gcs_param(now)
        elif name == self._name:
            self._answered(float(m.param_value), now)

    # -- steps ----------------------------------------------------------------------------
    def _ask_gcs_param(self, now: float, first: bool = False) -> None:
        if first:
            self._tries, self._allowed = 0, OPTIONAL_TRIES
        self._tries += 1
        self._due = now + PARAM_TIMEOUT_S
        for name in GCS_SYSID_PARAMS:
            self._send(M.MAVLink_param_request_read_message(*self.target, name.encode(), -1),
                       now)

    def _after_gcs_param(self, now: float) -> None:
        if self.apply and self.fence is not None:
            self.state = "upload"
            self.mission.upload(now, inclusion_polygon_items(self.fence))
        else:
            self._set_params(now)

    def _mission_progress(self, now: float) -> None:
        mc = self.mission
        if mc.busy:
            return
        if self.state == "upload":
            if mc.state == "failed":
                self.upload_error = mc.error
                self._download(now)   # nothing set on a fence not stored: read what is there
            else:
                self._set_params(now)
        elif self.state == "download":
            if mc.state == "failed":
                self.download_error = mc.error
            else:
                self.download = polygons_of(mc.items)
                if self.download is None:
                    self.download_error = f"{len(mc.items)} items, not inclusion polygons"
            self._read_params(now)

    def _set_params(self, now: float) -> None:
        self.state = "set"
        if not self.apply:
            self._download(now)
            return
        self._todo = [(name, M.MAVLink_param_set_message(
            *self.target, name.encode(), float(value),
            M.MAV_PARAM_TYPE_REAL32 if kind == "float" else M.MAV_PARAM_TYPE_INT32),
            MAX_RETRIES + 1) for name, (kind, value) in self.want.items()
            if not (name in GCS_SYSID_PARAMS and self.gcs_param is None)]
        self._next(now)

    def _download(self, now: float) -> None:
        if self.fence is None:
            self._read_params(now)
            return
        self.state = "download"
        self.mission.download(now)

    def _read_params(self, now: float) -> None:
        self.state = "read"
        names = [n for n in self.want if not (n in GCS_SYSID_PARAMS and self.gcs_param is None)]
        names += [n for n in self.extra if n not in names]
        self._todo = [(n, M.MAVLink_param_request_read_message(*self.target, n.encode(), -1),
                       OPTIONAL_TRIES if n in self.extra else MAX_RETRIES + 1) for n in names]
        self._next(now)

    def _next(self, now: float) -> None:
        if not self._todo:
            if self.state == "set":
                self._download(now)
            else:
                self._finish()
            return
        self._name, self._msg, self._allowed = self._todo.pop(0)
        self._tries = 1
        self._due = now + PARAM_TIMEOUT_S
        self._send(self._msg, now)

    def _answered(self, value: float | None, now: float) -> None:
        if self.state == "gcs_param":
            self._after_gcs_param(now)   # neither answered: a row says so
            return
        (self.echo if self.state == "set" else self.got)[self._name] = value
        self._name = ""
        self._next(now)

    def _finish(self) -> None:
        why = {n: "PARAM_SET refused" if v is not None else "no answer to PARAM_SET"
               for n, v in self.echo.items()}
        self.rows = ardupilot_table(
            self.safety, self.fence, self.want, self.got, gcs_param=self.gcs_param,
            uploaded=self.apply and self.fence is not None, upload_error=self.upload_error,
            download=self.download, download_error=self.download_error, set_failed=why)
        self.passed = all(r.ok for r in self.rows)
        self.state = "done"
        self._due = math.inf


def ardupilot_table(safety: AutopilotSafety, fence: list[tuple[float, float]] | None,
                    want: dict[str, tuple[str, float]], got: dict[str, float | None], *,
                    gcs_param: str | None, uploaded: bool, upload_error: str | None,
                    download: list[list[tuple[float, float]]] | None,
                    download_error: str | None, set_failed: dict[str, str]) -> list[CheckRow]:
    """The pre-flight rows of ArduPilot's fence and GCS failsafe, whichever transport set and
    read them (this module's :class:`ArdupilotSetup`, or MAVSDK's plugins in
    ``onboard.mavsdk_driver``): the upload (``uploaded``: it was tried), the fence read back
    against ``fence``, every parameter of ``want`` read back (``got``; None: not read), a
    failing one with why its set failed (``set_failed``: name -> what the transport said)."""
    rows: list[CheckRow] = []
    if uploaded:
        rows.append(CheckRow("fence upload", "MISSION_ACK ACCEPTED",
                             "accepted" if upload_error is None else upload_error,
                             upload_error is None))
    if safety.fence:
        if fence is not None and download_error is not None:
            rows.append(CheckRow("geofence", f"{len(fence)}-vertex inclusion polygon",
                                 f"download: {download_error}", False))
        else:
            rows += fence_rows(fence, download)
    for r in param_rows(want, {n: got.get(n) for n in want}):
        if r.item in GCS_SYSID_PARAMS and gcs_param is None:
            r = CheckRow(" / ".join(GCS_SYSID_PARAMS), r.want, "neither parameter answers",
                         False)
        elif not r.ok and r.item in set_failed:
            r = CheckRow(r.item, r.want, f"{r.got} ({set_failed[r.item]})", False)
        rows.append(r)
    return rows
