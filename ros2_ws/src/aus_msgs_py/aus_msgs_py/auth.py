"""Authenticated messages: an HMAC-SHA256 envelope on every AUS message (issue 17, part 2).

The Fast DDS of the PyPI wheels is built without DDS-Security, so SROS2 cannot work here;
instead every node signs what it publishes and checks what it receives with a key shared
by the nodes of one system. This module is that, in one place, with no ROS import
(the nodes only call `Authenticator.seal` and `Authenticator.verify`).

**The envelope.** A token, "aus1:RUN:SEQ:TIME:MAC", rides in each carrier where every
reader that does not know it ignores it, so the carrier types stay standard and decoders
of older builds still read signed messages:

| carrier | where the token is | what the MAC covers (besides the token's fields) |
|---|---|---|
| std_msgs/UInt8MultiArray (graph, teacher) | a last section "auth:utf8" of the section table | the table of the other sections and the payload bytes before the token |
| diagnostic_msgs/DiagnosticArray (failures, action, applied, metrics) | header.frame_id (unused otherwise) | the header stamp and every status: level, name, message, hardware id, key-values |
| std_msgs/String (episode summary) | a last JSON key "auth" | the JSON text without that key |

RUN is the publishing node's run id (random, new at every start: a restarted simulator is
a new run), SEQ its sequence number on that topic (0, 1, 2, ...), TIME the wall-clock
time of signing (ns), MAC = HMAC-SHA256(key, "aus1", topic, RUN, SEQ, TIME, payload)
in hex. The topic is covered too, so a message cannot be moved to another topic of the
same carrier (an action passed off as metrics).

**Verification** (`verify`) refuses, with the reason of `REASONS`:
- unsigned: no token, or a token without MAC (a node started with --insecure);
- forged: a MAC that does not match (another key, or an altered message), or a token that
  does not parse;
- replayed: a sequence number already accepted from that publisher (run and topic), or one
  more than REPLAY_WINDOW below the highest accepted (too old to tell). Within that window a
  sequence number not seen yet is accepted, late: the window of IPsec's anti-replay check
  (RFC 4303, 3.4.3). A strict "above the last" check refused genuine messages: a reader that
  matched a publisher late (transient local: its history comes then) after a rogue had
  replayed it a later one dropped that history (the fault suite's race, issue 17);
- expired: signed more than MAX_AGE_S from now (a message replayed from an earlier run,
  which no receiver saw, or clocks that disagree: keep the hosts' clocks synchronised).
An accepted message returns its `Envelope`, with the gap in sequence numbers it opens above
the highest one accepted from its publisher (`lost`: messages sent that have not arrived, issue
17 part 3); a late one that fills such a gap has `lost` -1.

With no key (`--insecure`) nothing is signed or refused: messages carry the token without
a MAC (so receivers still see runs and count gaps), and every message is accepted.
Bags keep the envelopes as received; reading a bag ignores them (old, unsigned bags read
the same), and `aus-replay` signs what it publishes anew.

**The key** (`resolve_key_file`, `load_key`): `--key-file FILE`, else $AUS_KEY_FILE, else
the default file $XDG_CONFIG_HOME/aus/key (~/.config/aus/key), created on first use with
mode 0600 (32 random bytes as hex), so two processes of one user on one machine need no
set-up; another host needs a copy. A key file that group or others may read or write is
refused, as is a missing --key-file (a typo would otherwise sign with a new key).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
import time
from dataclasses import dataclass
from pathlib import Path

VERSION = "aus1"
REASONS = ("unsigned", "forged", "replayed", "expired")
MAX_AGE_S = 60.0  # how far a signature's time may be from the receiver's clock
MAX_TRACKED = 4096  # publishers (run, topic) a receiver remembers (the oldest forgotten first)
# sequence numbers below a publisher's highest that are still told apart (more than any topic's history)
REPLAY_WINDOW = 4096
KEY_ENV = "AUS_KEY_FILE"
MIN_KEY_BYTES = 16
ARRAY_SECTION = "auth:utf8"  # the section of a UInt8MultiArray that holds the token
TEXT_KEY = "auth"  # the JSON key of a String (summary) that holds the token
_TEXT_MARK = f', "{TEXT_KEY}": "'
_HEX = frozenset("0123456789abcdef")
_MAX_INT64 = 2**63 - 1


class AuthError(ValueError):
    """A message refused by `Authenticator.verify`: `reason` is one of REASONS, the message says why."""

    def __init__(self, reason: str, text: str):
        super().__init__(text)
        self.reason = reason


class KeyFileError(ValueError):
    """A key file that cannot be used; the message names it and says what to do."""


@dataclass(frozen=True)
class Envelope:
    """What `verify` learnt of an accepted message's publisher."""

    run: str  # the publishing node's run id
    seq: int  # its sequence number on the topic
    time_ns: int  # when it was signed (the publisher's wall clock)
    lost: (
        int  # messages of that publisher (run, topic) skipped by this one (a gap in seq); -1: a late one filling a gap
    )


# ----- carriers: where the token is and what is signed ------------------------------------------
def _level(level) -> int:
    """A DiagnosticStatus level as an int (rclpy gives one byte, rosbags an int)."""
    return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


class _Diagnostics:
    """diagnostic_msgs/DiagnosticArray: the token in header.frame_id."""

    @staticmethod
    def token(msg) -> str | None:
        return str(msg.header.frame_id) or None

    @staticmethod
    def payload(msg) -> list:
        stamp = msg.header.stamp
        statuses = [
            [_level(s.level), s.name, s.message, s.hardware_id, [[kv.key, kv.value] for kv in s.values]]
            for s in msg.status
        ]
        return [json.dumps([int(stamp.sec), int(stamp.nanosec), statuses]).encode()]

    @staticmethod
    def strip(msg) -> None:
        msg.header.frame_id = ""

    @staticmethod
    def attach(msg, token: str) -> None:
        msg.header.frame_id = token


class _Sections:
    """std_msgs/UInt8MultiArray as `codecs` packs it: the token is the last section, "auth:utf8",
    at the end of the payload; the MAC covers the table of the other sections and the bytes before it."""

    @staticmethod
    def _auth_dim(msg):
        dims = msg.layout.dim
        return dims[-1] if len(dims) and dims[-1].label == ARRAY_SECTION else None

    @classmethod
    def token(cls, msg) -> str | None:
        dim = cls._auth_dim(msg)
        if dim is None:
            return None
        start, size = int(dim.stride), int(dim.size)
        data = memoryview(msg.data).cast("B")
        if start + size != len(data):  # the token must end the payload: nothing unsigned after it
            return ""
        try:
            return bytes(data[start:]).decode("ascii")
        except UnicodeDecodeError:
            return ""

    @classmethod
    def payload(cls, msg) -> list:
        dims = list(msg.layout.dim)
        end = int(dims.pop().stride) if cls._auth_dim(msg) is not None else None
        table = json.dumps(
            [int(msg.layout.data_offset), [[d.label, int(d.size), int(d.stride)] for d in dims]]
        ).encode()
        data = memoryview(msg.data).cast("B")
        return [table, data if end is None else data[:end]]

    @classmethod
    def strip(cls, msg) -> None:
        dim = cls._auth_dim(msg)
        if dim is not None:
            msg.layout.dim.pop()
            msg.data = bytes(memoryview(msg.data).cast("B")[: int(dim.stride)])

    @classmethod
    def attach(cls, msg, token: str) -> None:
        from std_msgs.msg import MultiArrayDimension

        raw = token.encode("ascii")
        offset = len(msg.data)
        if hasattr(msg.data, "frombytes"):  # rclpy's array.array: appended in place, no copy of the payload
            msg.data.frombytes(raw)
        else:
            msg.data = bytes(msg.data) + raw
        msg.layout.dim.append(MultiArrayDimension(label=ARRAY_SECTION, size=len(raw), stride=offset))


class _Text:
    """std_msgs/String holding a JSON object (the summary): the token is its last key."""

    @staticmethod
    def _split(msg) -> tuple[str, str | None]:
        """(the text without the token, the token or None)."""
        text = str(msg.data)
        at = text.rfind(_TEXT_MARK)
        if at < 0 or not text.endswith('"}'):
            return text, None
        token = text[at + len(_TEXT_MARK) : -2]
        return (text[:at] + "}", token) if '"' not in token and "\\" not in token else (text, "")

    @classmethod
    def token(cls, msg) -> str | None:
        return cls._split(msg)[1]

    @classmethod
    def payload(cls, msg) -> list:
        return [cls._split(msg)[0].encode()]

    @classmethod
    def strip(cls, msg) -> None:
        msg.data = cls._split(msg)[0]

    @staticmethod
    def attach(msg, token: str) -> None:
        text = str(msg.data)
        if not (text.startswith("{") and text.endswith("}") and len(text) > 2):
            raise ValueError("only a non-empty JSON object in a String can carry a signature")
        msg.data = f'{text[:-1]}{_TEXT_MARK}{token}"}}'


def _carrier(msg):
    if hasattr(msg, "layout"):
        return _Sections
    if hasattr(msg, "status"):
        return _Diagnostics
    if isinstance(getattr(msg, "data", None), str):
        return _Text
    raise TypeError(f"{type(msg).__name__} is not an AUS message carrier (UInt8MultiArray, DiagnosticArray, String)")


def _parse(token: str) -> tuple[str, int, int, str] | None:
    """(run, seq, time_ns, mac) of a well-formed token, else None."""
    parts = token.split(":")
    if len(parts) != 5 or parts[0] != VERSION:
        return None
    _, run, seq, when, mac = parts
    if (
        not (1 <= len(run) <= 32 and set(run) <= _HEX)
        or not (seq.isdigit() and when.isdigit())
        or len(seq) > 19
        or len(when) > 19
    ):
        return None
    if mac and not (len(mac) == 64 and set(mac) <= _HEX):
        return None
    if int(seq) > _MAX_INT64 or int(when) > _MAX_INT64:
        return None
    return run, int(seq), int(when), mac


# ----- the authenticator --------------------------------------------------------------------------
class Authenticator:
    """Signs what one node publishes and checks what it receives (module docstring).

    One per node: it numbers the node's messages per topic and remembers, per publisher
    (run, topic), the sequence numbers it accepted (`_Window`). key None: insecure (nothing is
    signed or refused). `clock` (ns) is for tests.
    """

    def __init__(
        self, key: bytes | None, *, run_id: str | None = None, clock=time.time_ns, max_age_s: float = MAX_AGE_S
    ):
        if key is not None and len(key) < MIN_KEY_BYTES:
            raise ValueError(f"a key needs at least {MIN_KEY_BYTES} bytes, got {len(key)}")
        self._key = key
        self.run_id = run_id if run_id is not None else secrets.token_hex(8)
        self._clock, self._max_age_ns = clock, int(max_age_s * 1e9)
        self._next_seq: dict[str, int] = {}
        self._windows: dict[tuple[str, str], _Window] = {}

    @property
    def secure(self) -> bool:
        return self._key is not None

    def _mac(self, topic: str, run: str, seq: int, when: int, parts: list) -> str:
        mac = hmac.new(self._key, f"{VERSION}\n{topic}\n{run}\n{seq}\n{when}\n".encode(), hashlib.sha256)
        for part in parts:
            mac.update(part)
        return mac.hexdigest()

    def seal(self, topic: str, msg):
        """Sign `msg` for `topic` in place (an envelope it carried before is replaced) and return it."""
        carrier = _carrier(msg)
        carrier.strip(msg)
        seq = self._next_seq.get(topic, 0)
        self._next_seq[topic] = seq + 1
        when = self._clock()
        mac = self._mac(topic, self.run_id, seq, when, carrier.payload(msg)) if self.secure else ""
        carrier.attach(msg, f"{VERSION}:{self.run_id}:{seq}:{when}:{mac}")
        return msg

    def verify(self, topic: str, msg) -> Envelope | None:
        """The envelope of a message received on `topic`, if it is authentic; AuthError (its reason) if not.
        Insecure: every message passes (None if it carries no readable envelope)."""
        carrier = _carrier(msg)
        token = carrier.token(msg)
        parsed = _parse(token) if token else None
        if not self.secure:
            return None if parsed is None else self._track(topic, *parsed[:3], replay_ok=True)
        if token is None:
            raise AuthError(
                "unsigned", f"unsigned message on {topic} (from a node without the key, or started with --insecure)"
            )
        if parsed is None:
            raise AuthError("forged", f"message on {topic} with a malformed signature")
        run, seq, when, mac = parsed
        if not mac:
            raise AuthError("unsigned", f"unsigned message on {topic} from run {run} (a node started with --insecure)")
        if not hmac.compare_digest(mac, self._mac(topic, run, seq, when, carrier.payload(msg))):
            raise AuthError("forged", f"message on {topic} with a wrong signature (another key, or altered)")
        age_s = (self._clock() - when) / 1e9
        if abs(age_s) * 1e9 > self._max_age_ns:
            raise AuthError(
                "expired",
                f"message on {topic} signed {age_s:+.0f} s from now (a replay of an earlier run, or clocks that disagree)",
            )
        return self._track(topic, run, seq, when)

    def _track(self, topic: str, run: str, seq: int, when: int, replay_ok: bool = False) -> Envelope:
        """Remember `seq` of publisher (run, topic) in its window; AuthError "replayed" if seen or too old (unless `replay_ok`)."""
        key = (run, topic)
        window = self._windows.pop(key, None)  # re-inserted last: the dictionary's order is the age of the last message
        if window is None:
            window = _Window(seq)
        lost = window.add(seq)
        self._windows[key] = window
        while len(self._windows) > MAX_TRACKED:
            del self._windows[next(iter(self._windows))]
        if lost is None:
            if not replay_ok:
                raise AuthError("replayed", f"replayed message on {topic}: sequence number {seq} of run {run}, "
                                f"{'seen already' if seq > window.highest - REPLAY_WINDOW else 'older than the replay window'} "
                                f"(highest {window.highest})")  # fmt: skip
            lost = 0
        return Envelope(run, seq, when, lost)


class _Window:
    """The sequence numbers of one publisher seen within REPLAY_WINDOW below its highest (a bit mask: bit i is highest - i)."""

    __slots__ = ("highest", "seen", "first")

    def __init__(self, seq: int):
        self.highest, self.seen, self.first = seq, 0, seq  # gaps are counted from the first one received

    def add(self, seq: int) -> int | None:
        """Mark `seq` seen: the messages it shows lost (a gap above the highest), -1 for a late one filling a gap,
        0 for one older than the first received; None if it was seen already or is too old to tell."""
        if seq > self.highest:
            shift = seq - self.highest
            self.seen = ((self.seen << shift) | 1) & ((1 << REPLAY_WINDOW) - 1) if shift < REPLAY_WINDOW else 1
            self.highest = seq
            return shift - 1
        age = self.highest - seq
        if age >= REPLAY_WINDOW or self.seen >> age & 1:
            return None
        self.seen |= 1 << age
        return -1 if seq > self.first else 0


# ----- the key ------------------------------------------------------------------------------------
def default_key_file(environ=os.environ) -> Path:
    """$XDG_CONFIG_HOME/aus/key, or ~/.config/aus/key (XDG's default)."""
    base = environ.get("XDG_CONFIG_HOME", "")
    return (Path(base) if os.path.isabs(base) else Path.home() / ".config") / "aus" / "key"


def resolve_key_file(option: str | None, environ=os.environ) -> tuple[Path, bool]:
    """(the key file to use, whether it is the default one, created if missing): --key-file, else $AUS_KEY_FILE, else the default."""
    given = option if option is not None else environ.get(KEY_ENV) or None
    if given is not None:
        if not str(given).strip():
            raise KeyFileError(f"empty key file path{'' if option is not None else f' in ${KEY_ENV}'}")
        return Path(given).expanduser(), False
    return default_key_file(environ), True


def _create_key(path: Path) -> None:
    """A new random key at `path` (mode 0600, its folder 0700), unless another process made one first."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, (secrets.token_hex(32) + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.link(
            tmp, path
        )  # atomic, and never over a key that exists: a process starting at the same moment keeps its own
    except FileExistsError:
        pass
    finally:
        tmp.unlink()


def load_key(path: Path, create: bool = False) -> bytes:
    """The key in `path` (its bytes, surrounding whitespace removed); KeyFileError if it cannot be used.
    `create`: make a new one if the file does not exist (the default key file)."""
    path = Path(path)
    try:
        if create and not path.exists():
            _create_key(path)
        info = path.stat()
        if not stat.S_ISREG(info.st_mode):
            raise KeyFileError(f"key file {path} is not a file")
        if info.st_mode & 0o077:
            raise KeyFileError(f"key file {path} is open to group or others (mode {stat.S_IMODE(info.st_mode):04o}): "
                               f"`chmod 600 {path}`, and if others may have read it, make a new key and copy it to every host")  # fmt: skip
        key = path.read_bytes().strip()
    except FileNotFoundError:
        raise KeyFileError(f"key file {path} does not exist: copy the key of the other hosts there (mode 0600), or leave out "
                           f"--key-file and ${KEY_ENV} to use {default_key_file()} (created on first use)") from None  # fmt: skip
    except OSError as error:
        raise KeyFileError(f"cannot use the key file {path}: {error.strerror or error}") from None
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(f"key file {path} holds {len(key)} bytes, at least {MIN_KEY_BYTES} are needed "
                           "(e.g. python3 -c 'import secrets; print(secrets.token_hex(32))' > FILE; chmod 600 FILE)")  # fmt: skip
    return key
