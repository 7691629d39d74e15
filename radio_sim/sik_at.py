"""SiK AT command mode: the ``+++`` guard-time detector, the line editor and the commands.

Follows ArduPilot/SiK ``Firmware/radio/at.c`` (``at_plus_detector``, ``at_timer``, ``at_input``,
``at_command``, ``at_i``, ``at_s``) and ``Firmware/radio/parameters.c`` (S-register table, defaults,
``param_check``/``param_set``):

* ``+++`` is recognised only after 1 s without serial input and becomes AT mode after another 1 s
  without input; then the radio answers ``OK``.  The ``+`` bytes themselves are also passed on as
  data, as in the firmware.  A fourth ``+`` restarts the second guard time; any other byte resets.
* In AT mode every printable byte is upper-cased and echoed, backspace/DEL erase, CR runs the
  command (echoed as CR LF); more than 16 characters abandon AT mode.
* Commands: ``AT`` (OK), ``ATI``/``ATI0``-``ATI7``, ``ATSn?``, ``ATSn=v``, ``AT&W``/``AT&F``
  (OK; nothing is persisted), ``ATO`` (back to data), and ``RT...``, which is sent over the air and
  run by the far radio, whose reply comes back the same way.  ``ATZ`` (reboot) is answered with
  ``ERROR`` here: registers other than ``TXPOWER`` and ``MAVLINK``, which SiK applies at once, take
  effect only after a reboot on a real radio, and a reboot is not emulated.
"""

from __future__ import annotations

from collections.abc import Callable

#: parameters.c: name and default of each S register (ArduPilot/SiK master).
PARAM_DEFAULTS: tuple[tuple[str, int], ...] = (
    ("FORMAT", 25),
    ("SERIAL_SPEED", 57),
    ("AIR_SPEED", 64),
    ("NETID", 25),
    ("TXPOWER", 20),
    ("ECC", 0),
    ("MAVLINK", 1),
    ("OPPRESEND", 0),
    ("MIN_FREQ", 915000),
    ("MAX_FREQ", 928000),
    ("NUM_CHANNELS", 50),
    ("DUTY_CYCLE", 100),
    ("LBT_RSSI", 0),
    ("MANCHESTER", 0),
    ("RTSCTS", 0),
    ("MAX_WINDOW", 131),
)
PARAM_INDEX = {name: i for i, (name, _) in enumerate(PARAM_DEFAULTS)}
#: serial.c: valid SERIAL_SPEED codes and their baud rates.
SERIAL_SPEEDS = {1: 1200, 2: 2400, 4: 4800, 9: 9600, 19: 19200, 38: 38400, 57: 57600,
                 115: 115200, 230: 230400}
AT_CMD_MAXLEN = 16
GUARD_TIME_S = 1.0

# at.c +++ detector states
_IDLE, _PLUS1, _PLUS2, _PLUS3, _ENABLE = range(5)


class PlusDetector:
    """``at_plus_detector`` + ``at_timer``, fed whole serial chunks with their arrival times."""

    def __init__(self) -> None:
        self.state = _IDLE
        self.last_arrival = float("-inf")

    def feed(self, data: bytes, first_arrival: float, last_arrival: float) -> float | None:
        """Process bytes arriving back to back; return when AT mode would start, if armed."""
        if self.state == _IDLE and first_arrival - self.last_arrival >= GUARD_TIME_S:
            self.state = _PLUS1  # the idle timer ran out before this chunk
        if data.strip(b"+"):
            # any other byte resets; later '+' in IDLE keep it IDLE
            self.state = _IDLE
        else:
            for _ in range(len(data)):
                if self.state in (_PLUS1, _PLUS2, _PLUS3):
                    self.state += 1
                else:
                    break  # IDLE stays IDLE, ENABLE stays ENABLE (timer restarts)
        self.last_arrival = last_arrival
        return last_arrival + GUARD_TIME_S if self.state == _ENABLE else None

    def fired(self) -> None:
        """The second guard time passed: AT mode is on, the detector waits for idle again."""
        self.state = _IDLE


class AtEngine:
    """S registers and the AT command interpreter of one radio.

    ``set_txpower(dbm) -> int`` applies and snaps a transmit power; ``max_txpower`` is the board's
    ``BOARD_MAXTXPOWER``; ``info`` answers ``ATI6``/``ATI7`` and the banner lines.
    """

    def __init__(self, values: dict[str, int], max_txpower: int,
                 set_txpower: Callable[[int], int], set_framing: Callable[[bool], None],
                 info: Callable[[int], str]) -> None:
        self.values = [values.get(name, default) for name, default in PARAM_DEFAULTS]
        self.max_txpower = max_txpower
        self._set_txpower = set_txpower
        self._set_framing = set_framing
        self._info = info
        self.mode_active = False
        self.cmd = bytearray()

    def get(self, name: str) -> int:
        """Value of S register ``name``."""
        return self.values[PARAM_INDEX[name]]

    def param_set(self, reg: int, value: int) -> bool:
        """``param_set``: check, apply the immediately effective ones, store."""
        name = PARAM_DEFAULTS[reg][0]
        if name == "FORMAT":
            return False
        if name == "SERIAL_SPEED" and value not in SERIAL_SPEEDS:
            return False
        if name == "AIR_SPEED" and value > 256:
            return False
        if name == "TXPOWER":
            if value > self.max_txpower:
                return False
            value = self._set_txpower(value)
        if name in ("ECC", "MAVLINK", "OPPRESEND") and value > 1:
            return False
        if name == "MAVLINK":
            self._set_framing(bool(value))
        self.values[reg] = value
        return True

    def execute(self, cmd: str) -> tuple[str, str | None]:
        """Run one command line; return (reply text, remote command to send or None)."""
        if cmd.startswith("RT"):
            return "", cmd
        if not cmd.startswith("AT"):
            return "", None
        rest = cmd[2:]
        if rest == "":
            return "OK\n", None
        head = rest[0]
        if head == "&":
            return ("OK\n" if rest[1:] in ("W", "F") else "ERROR\n"), None
        if head == "I":
            return self._ati(rest[1:]), None
        if head == "O":
            self.mode_active = False
            return "", None
        if head == "S":
            return self._ats(rest[1:]), None
        return "ERROR\n", None

    def _ati(self, arg: str) -> str:
        if arg in ("", "0"):
            return self._info(0) + "\n"
        if arg == "1":
            return self._info(1) + "\n"
        if arg in ("2", "3", "4", "6", "7"):
            return self._info(int(arg)) + "\n"
        if arg == "5":
            return "".join(f"S{i}: {name}={self.values[i]}\n"
                           for i, (name, _) in enumerate(PARAM_DEFAULTS))
        return "ERROR\n"

    def _ats(self, arg: str) -> str:
        i = 0
        while i < len(arg) and arg[i].isdigit():
            i += 1
        reg = int(arg[:i]) if i else 0
        if reg >= len(PARAM_DEFAULTS):
            return "ERROR\n"
        op = arg[i:i + 1]
        if op == "?":
            return f"{self.values[reg]}\n"
        if op == "=" and reg > 0:
            j = i + 1
            k = j
            while k < len(arg) and arg[k].isdigit():
                k += 1
            value = int(arg[j:k]) if k > j else 0
            if self.param_set(reg, value):
                return "OK\n"
        return "ERROR\n"

    def input(self, c: int) -> tuple[bytes, str | None]:
        """``at_input`` for one byte: (echo bytes, completed command line or None)."""
        if c == 0x0D:
            line = self.cmd.decode("ascii")
            self.cmd.clear()
            return b"\r\n", line
        if c in (0x08, 0x7F):
            if self.cmd:
                self.cmd.pop()
                return b"\b \b", None
            return b"", None
        if len(self.cmd) < AT_CMD_MAXLEN:
            if 0x20 <= c < 0x7F:
                c = ord(chr(c).upper())
                self.cmd.append(c)
                return bytes((c,)), None
            return b"", None
        # overflow: leave AT mode so a stray escape cannot lock the port up
        self.mode_active = False
        self.cmd.clear()
        return b"", None


def crlf(text: str) -> bytes:
    """The firmware's ``putchar``: every LF goes out as CR LF."""
    return text.replace("\n", "\r\n").encode("ascii")
