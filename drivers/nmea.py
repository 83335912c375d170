"""GPS NMEA 0183: a robust sentence splitter, a parser to `Fix`, a serial reader.

Three layers, each usable on its own:

`NmeaSplitter` — bytes in (any chunking), candidate sentences out. It copes with
what real receivers send (the captures in tests use them all):
  - CR, LF, CRLF or LFCR line ends, or none: a sentence also ends where the next
    ``$`` (or ``!``) starts (run-together sentences), and a sentence whose tail is
    a complete ``*HH`` checksum is taken at once without waiting for the line end;
  - ``$$GNGSA`` style doubled starts (the empty sentence between is ignored);
  - terminal escape codes (``ESC [ ... letter``, e.g. a console clearing itself
    in the middle of a sentence) are removed before the checksum is checked;
  - binary noise between sentences is counted in bytes (`noise_bytes`) and skipped;
    a sentence containing non-printable bytes is malformed ("binary");
  - a line longer than `max_sentence_len` is cut off and counted ("too-long"); the
    buffer is bounded.

`NmeaParser` — a sentence in, pynmea2 with checksums enforced, RMC / GGA / VTG /
GNS (and ZDA for the date) from any talker of `TALKERS`, fields converted and
range-checked, sentences of one epoch (same UTC time of day; VTG joins the epoch
being assembled) merged into one `Fix` emitted when the next epoch starts (or on
`poll` after `hold_s`, or `flush`).

**Checksums**: a sentence without ``*HH`` is REJECTED ("missing-checksum"):
pynmea2 would accept it unless `check=True`, but a sentence cut off by a torn line
(the triton400 capture's ``$GPGGA,030130``) looks exactly like one without a
checksum, and every receiver in the captures sends checksums (NMEA 0183 v2+).

**Fix validity**: a sentence says valid when RMC status is ``A`` (and its mode, if
any, is not N/E/M/S/V), GGA quality is 1, 2, 3, 4 or 5 (0 invalid, 6 estimated,
7 manual, 8 simulator), GNS mode has at least one of A D F R P; an epoch is valid
when at least one of its sentences says valid and none says invalid, and it has a
latitude and longitude. Estimated (dead-reckoning) fixes are NOT valid: in a
tunnel the timeline marks samples unpositioned rather than guess.

Every sentence is counted once: ``sentences = parsed + ignored + sum(malformed)``
(`NmeaStats.consistent`). `ignored` (by type) are well-formed sentences of other
types (GSV, GSA, GLL, TXT, proprietary ``$P...``, unknown talkers).

`NmeaReader` — a serial port (pyserial; a pty works) read in its own thread;
fixes and the raw sentences go to bounded queues.
"""

from __future__ import annotations

import calendar
import collections
import datetime as _dt
import math
import re
import threading
from dataclasses import dataclass, field

import pynmea2

from .serial_io import SerialReader

TALKERS = frozenset({"GP", "GN", "GL", "GA", "BD", "GB", "QZ", "GI", "GQ"})
KNOT_MPS = 1852.0 / 3600.0
_VALID_MODES = frozenset("ADFRP")
_INVALID_RMC_MODES = frozenset("NEMSV")
_ESC = re.compile(rb"\x1b(\[[0-9;?]*[ -/]*[@-~]|[@-Z\\-_])")
_TAIL_CHECKSUM = re.compile(rb"\*[0-9A-Fa-f]{2}$")
_START_RE = re.compile(rb"[$!]")
_NON_PRINTABLE = re.compile(rb"[^\x20-\x7e]")
_CHECKSUM_FIELD = re.compile(r"[0-9A-Fa-f]{2}")


@dataclass(frozen=True)
class Fix:
    """One GPS epoch.

    Attributes
    ----------
    receive_monotonic_s : float
        `time.monotonic()` when the epoch's first sentence was received, s.
    utc_s : float
        UTC of the fix as POSIX seconds (nan when no date was seen yet).
    lat_deg, lon_deg : float
        WGS84 latitude/longitude, degrees (nan if not sent).
    speed_mps : float
        Speed over ground, m/s (nan if not sent).
    course_deg : float
        Course over ground, degrees true (nan if not sent).
    valid : bool
        See the module docstring.
    quality : int
        GGA fix quality (0..8), or -1 when no GGA was in the epoch.
    hdop : float
        Horizontal dilution of precision (nan if not sent).
    sats : int
        Satellites used (-1 if not sent).
    talker : str
        Talker of the epoch's first sentence (GP, GN, ...).
    time_of_day_s : float
        UTC time of day, s (always present).
    """

    receive_monotonic_s: float
    utc_s: float
    lat_deg: float
    lon_deg: float
    speed_mps: float
    course_deg: float
    valid: bool
    quality: int
    hdop: float
    sats: int
    talker: str
    time_of_day_s: float = math.nan


@dataclass
class NmeaStats:
    """What the splitter and parser saw (see the module docstring)."""

    bytes_in: int = 0
    noise_bytes: int = 0
    escape_codes: int = 0
    sentences: int = 0
    parsed: int = 0
    ignored: collections.Counter = field(default_factory=collections.Counter)
    malformed: collections.Counter = field(default_factory=collections.Counter)
    fixes: int = 0
    valid_fixes: int = 0
    late_sentences: int = 0

    def consistent(self) -> bool:
        return self.sentences == self.parsed + sum(self.ignored.values()) + sum(self.malformed.values())

    def as_dict(self) -> dict:
        return {"bytes_in": self.bytes_in, "noise_bytes": self.noise_bytes,
                "escape_codes": self.escape_codes, "sentences": self.sentences,
                "parsed": self.parsed, "ignored": dict(self.ignored),
                "malformed": dict(self.malformed), "fixes": self.fixes,
                "valid_fixes": self.valid_fixes, "late_sentences": self.late_sentences}


class NmeaSplitter:
    """Bytes → candidate sentences (str, starting with ``$``/``!``). See the module doc."""

    def __init__(self, stats: NmeaStats | None = None, max_sentence_len: int = 160) -> None:
        self.stats = stats if stats is not None else NmeaStats()
        self.max_len = int(max_sentence_len)
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        st = self.stats
        st.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[bytes] = []
        # Complete lines first (CR or LF ends a line; empty lines vanish).
        last_end = max(buf.rfind(b"\r"), buf.rfind(b"\n"))
        if last_end >= 0:
            lines = re.split(rb"[\r\n]+", bytes(buf[:last_end + 1]))
            del buf[:last_end + 1]
            for line in lines:
                self._line(line, out, complete=True)
        # The unterminated rest: take whatever sentences in it are already complete.
        if buf:
            rest = bytes(buf)
            buf.clear()
            tail = self._line(rest, out, complete=False)
            if tail is not None:
                if len(tail) > self.max_len:
                    st.sentences += 1
                    st.malformed["too-long"] += 1
                else:
                    buf += tail
        return out

    def flush(self) -> list[bytes]:
        """End of stream: what is left is an unterminated sentence."""
        out: list[bytes] = []
        if self._buf:
            rest = bytes(self._buf)
            self._buf.clear()
            self._line(rest, out, complete=True)
        return out

    def _line(self, line: bytes, out: list[bytes], complete: bool) -> bytes | None:
        """Split one line into sentences; return the incomplete tail when not `complete`."""
        st = self.stats
        if b"\x1b" in line:
            line, n = _ESC.subn(b"", line)
            st.escape_codes += n
            # an escape code cut by the chunking stays in the tail and is removed
            # once complete (the tail is split again with the next bytes)
        # positions of sentence starts
        starts = [m.start() for m in _START_RE.finditer(line)]
        if not starts:
            # no sentence start at all: noise
            st.noise_bytes += len(line)
            return None
        st.noise_bytes += starts[0]
        pieces = [line[a:b] for a, b in zip(starts, starts[1:] + [len(line)])]
        tail = None
        if not complete:
            last = pieces.pop()
            if _TAIL_CHECKSUM.search(last):
                pieces.append(last)
            else:
                tail = last
        for p in pieces:
            if len(p) <= 1:
                continue   # "$$": the empty sentence before the real one
            st.sentences += 1
            if len(p) > self.max_len:
                st.malformed["too-long"] += 1
                continue
            out.append(p)
        return tail


#: distinct tally keys kept from the wire (sentence types, talkers): beyond, "other"
MAX_TALLY_KEYS = 32
_TALLY_UNSAFE = re.compile(r"[^A-Za-z0-9-]")


def _tally(counter: collections.Counter, key: str) -> None:
    """Count a key taken from the wire: made safe for logs and the status (letters, digits,
    '-'; at most 16) and bounded in number, so hostile sentences cannot grow memory."""
    key = _TALLY_UNSAFE.sub("?", key)[:16] or "?"
    if key not in counter and len(counter) >= MAX_TALLY_KEYS:
        key = "other"
    counter[key] += 1


def _f(text: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


def _angle(value: str, hemi: str, max_deg: float) -> float:
    """NMEA ddmm.mmmm / dddmm.mmmm + hemisphere → signed degrees (nan if absent).
    Raises ValueError when present but malformed."""
    if not value and not hemi:
        return math.nan
    if not value or hemi not in ("N", "S", "E", "W"):
        raise ValueError(f"angle {value!r} {hemi!r}")
    v = float(value)
    deg = int(v // 100)
    minutes = v - 100 * deg
    if not (0 <= minutes < 60) or deg > max_deg:
        raise ValueError(f"angle {value!r}")
    a = deg + minutes / 60.0
    if a > max_deg:
        raise ValueError(f"angle {value!r} beyond {max_deg}")
    return -a if hemi in ("S", "W") else a


def _tod(ts) -> float:
    if not isinstance(ts, _dt.time):
        # pynmea2 hands back the raw text when it cannot read the time ("256199")
        raise BadDate(f"time of day {ts!r}")
    return ts.hour * 3600 + ts.minute * 60 + ts.second + ts.microsecond * 1e-6


class BadDate(ValueError):
    """A date or time field that is no calendar date/time (an RMC's 310299, a ZDA's month 13)."""


#: the dates a fix may carry: a GPS receiver cannot be before GPS time began, and a year
#: beyond this is a receiver's garbage (it also keeps `timedelta` and `timegm` in range)
_MIN_DATE = _dt.date(1980, 1, 6)
_MAX_DATE = _dt.date(2200, 1, 1)


def _date(value) -> _dt.date:
    """A date field as pynmea2 gives it, checked: a `datetime.date` in [1980-01-06, 2200-01-01)."""
    if not isinstance(value, _dt.date) or isinstance(value, _dt.datetime):
        # pynmea2 returns the raw text of a date it cannot read (Feb 31, month 00)
        raise BadDate(f"date {value!r} is no calendar date")
    if not (_MIN_DATE <= value < _MAX_DATE):
        raise BadDate(f"date {value.isoformat()} outside {_MIN_DATE.isoformat()}..{_MAX_DATE.isoformat()}")
    return value


@dataclass
class _Epoch:
    tod: float
    rx: float
    talker: str
    lat: float = math.nan
    lon: float = math.nan
    speed: float = math.nan
    course: float = math.nan
    quality: int = -1
    hdop: float = math.nan
    sats: int = -1
    date: _dt.date | None = None
    says_valid: bool = False
    says_invalid: bool = False


class NmeaParser:
    """Sentences → `Fix`es (one per epoch). See the module docstring.

    Parameters
    ----------
    hold_s : float
        `poll(now)` emits the epoch being assembled once its first sentence is
        this old (for receivers whose next epoch is late).
    """

    def __init__(self, stats: NmeaStats | None = None, hold_s: float = 1.5) -> None:
        self.stats = stats if stats is not None else NmeaStats()
        self.hold_s = float(hold_s)
        self._epoch: _Epoch | None = None
        self._date: _dt.date | None = None
        self._last_tod: float | None = None
        self._emitted_tod: float | None = None

    # -- parsing one sentence
    def _classify(self, raw: bytes):
        """pynmea2 object or a reason string."""
        st = self.stats
        if _NON_PRINTABLE.search(raw):
            return "binary"
        text = raw.decode("ascii")
        star = text.rfind("*")
        if star < 0:
            return "missing-checksum"
        if not _CHECKSUM_FIELD.fullmatch(text[star + 1:]):
            return "truncated"
        try:
            msg = pynmea2.parse(text, check=True)
        except pynmea2.ChecksumError:
            return "checksum"
        except (pynmea2.ParseError, ValueError, TypeError, AttributeError, IndexError):
            head = text[1:star].split(",", 1)[0]
            if head.startswith("P") or (len(head) == 5 and head.isalnum()):
                # well-formed container, a type pynmea2 cannot read: not our business
                _tally(st.ignored, head[2:] if len(head) == 5 and not head.startswith("P") else "proprietary")
                return None
            return "parse"
        return msg

    def push(self, raw: bytes, rx_s: float) -> list[Fix]:
        """One candidate sentence (from `NmeaSplitter`); returns fixes completed by it."""
        st = self.stats
        res = self._classify(raw)
        if res is None:
            return []
        if isinstance(res, str):
            st.malformed[res] += 1
            return []
        msg = res
        talker = getattr(msg, "talker", "")
        stype = getattr(msg, "sentence_type", "")
        if isinstance(msg, pynmea2.ProprietarySentence) or not talker:
            st.ignored["proprietary"] += 1
            return []
        if talker not in TALKERS:
            _tally(st.ignored, f"talker-{talker}")
            return []
        if stype not in ("RMC", "GGA", "VTG", "GNS", "ZDA"):
            _tally(st.ignored, stype)
            return []
        # a field's error rejects this sentence only: `_use` changes no state before
        # every field of the sentence has been read and checked
        try:
            return self._use(msg, stype, talker, rx_s)
        except BadDate:
            st.malformed["bad-date"] += 1
            return []
        except (ValueError, TypeError, AttributeError, IndexError, OverflowError):
            st.malformed["bad-field"] += 1
            return []

    def _use(self, msg, stype: str, talker: str, rx_s: float) -> list[Fix]:
        st = self.stats
        out: list[Fix] = []
        if stype == "ZDA":
            try:
                d = _date(_dt.date(int(msg.year), int(msg.month), int(msg.day)))
            except (TypeError, ValueError, OverflowError) as exc:
                raise BadDate(f"ZDA date {msg.year!r}-{msg.month!r}-{msg.day!r}: {exc}") from None
            tod = _tod(msg.timestamp)
            st.parsed += 1
            self._date = d
            self._last_tod = tod
            return out
        if stype == "VTG":
            spd_kmph = _f(msg.spd_over_grnd_kmph)
            spd = spd_kmph / 3.6 if not math.isnan(spd_kmph) else _f(msg.spd_over_grnd_kts) * KNOT_MPS
            course = _f(msg.true_track)
            mode = (getattr(msg, "faa_mode", "") or "")[:1]
            st.parsed += 1
            e = self._epoch
            if e is None:
                return out   # no epoch to join (receiver sends VTG first): speed of no fix
            if not math.isnan(spd):
                e.speed = spd
            if not math.isnan(course):
                e.course = course
            if mode and mode in _INVALID_RMC_MODES:
                e.says_invalid = True
            return out
        lat = _angle(msg.lat, msg.lat_dir, 90.0)
        lon = _angle(msg.lon, msg.lon_dir, 180.0)
        if msg.timestamp is None:
            if math.isnan(lat) and math.isnan(lon):
                # a void sentence of a receiver without time yet ("$GPGGA,,,,,,0,,,,M,,M,,"):
                # well-formed, carries nothing
                st.ignored[f"{stype}-void"] += 1
                return out
            raise ValueError("position without time")
        tod = _tod(msg.timestamp)
        fields: dict = {}
        if stype == "RMC":
            status = msg.status
            mode = (getattr(msg, "mode_indicator", "") or "")[:1]
            if status == "A" and not (mode and mode in _INVALID_RMC_MODES):
                fields["valid"] = True
            elif status in ("A", "V"):
                fields["valid"] = False
            else:
                raise ValueError(f"RMC status {status!r}")
            fields["speed"] = _f(msg.spd_over_grnd) * KNOT_MPS
            fields["course"] = _f(msg.true_course)
            if msg.datestamp not in (None, ""):
                fields["date"] = _date(msg.datestamp)
        elif stype == "GGA":
            q = msg.gps_qual
            if q not in (None, ""):
                q = int(q)
                if not (0 <= q <= 8):
                    raise ValueError(f"GGA quality {q}")
                fields["quality"] = q
                fields["valid"] = 1 <= q <= 5
            fields["hdop"] = _f(msg.horizontal_dil)
            sats = _f(msg.num_sats)
            fields["sats"] = -1 if math.isnan(sats) else int(sats)
        else:  # GNS
            mode = msg.mode_indicator or ""
            if mode:
                fields["valid"] = any(ch in _VALID_MODES for ch in mode)
            fields["hdop"] = _f(msg.hdop)
            sats = _f(msg.num_sats)
            fields["sats"] = -1 if math.isnan(sats) else int(sats)
        st.parsed += 1
        e = self._epoch
        if e is not None and e.tod != tod:
            out += self._emit()
            e = None
        if e is None:
            if self._emitted_tod is not None and tod == self._emitted_tod:
                st.late_sentences += 1   # its epoch was already emitted (held too long)
                return out
            e = self._epoch = _Epoch(tod=tod, rx=rx_s, talker=talker)
        if not math.isnan(lat) and not math.isnan(lon):
            e.lat, e.lon = lat, lon
        for k in ("speed", "course", "hdop"):
            v = fields.get(k, math.nan)
            if not math.isnan(v):
                setattr(e, k, v)
        if "quality" in fields:
            e.quality = fields["quality"]
        if fields.get("sats", -1) >= 0:
            e.sats = fields["sats"]
        if "date" in fields:
            e.date = fields["date"]
        if "valid" in fields:
            if fields["valid"]:
                e.says_valid = True
            else:
                e.says_invalid = True
        return out

    def _emit(self) -> list[Fix]:
        e, self._epoch = self._epoch, None
        if e is None:
            return []
        # date: the epoch's own (RMC), else the last known one, rolled over at midnight
        if e.date is not None:
            date = e.date
        elif self._date is not None:
            date = self._date
            if self._last_tod is not None and e.tod < self._last_tod - 43200 and date < _MAX_DATE:
                date = date + _dt.timedelta(days=1)
        else:
            date = None
        if date is not None:
            self._date = date
        self._last_tod = e.tod
        self._emitted_tod = e.tod
        try:
            utc = (calendar.timegm(date.timetuple()) + e.tod) if date is not None else math.nan
        except (AttributeError, OverflowError, ValueError):  # unreachable with _date's checks; never raise here
            utc = math.nan
        has_pos = not (math.isnan(e.lat) or math.isnan(e.lon))
        valid = bool(e.says_valid and not e.says_invalid and has_pos)
        fix = Fix(receive_monotonic_s=e.rx, utc_s=float(utc), lat_deg=e.lat, lon_deg=e.lon,
                  speed_mps=e.speed, course_deg=e.course, valid=valid, quality=e.quality,
                  hdop=e.hdop, sats=e.sats, talker=e.talker, time_of_day_s=e.tod)
        self.stats.fixes += 1
        self.stats.valid_fixes += int(valid)
        return [fix]

    def poll(self, now_s: float) -> list[Fix]:
        """Emit the epoch being assembled if it is older than `hold_s`."""
        e = self._epoch
        if e is not None and now_s - e.rx >= self.hold_s:
            return self._emit()
        return []

    def flush(self) -> list[Fix]:
        return self._emit()


class NmeaDecoder:
    """Splitter + parser: ``feed(bytes, rx_s) -> list[Fix]``, never raising."""

    def __init__(self, hold_s: float = 1.5, max_sentence_len: int = 160) -> None:
        self.stats = NmeaStats()
        self.splitter = NmeaSplitter(self.stats, max_sentence_len)
        self.parser = NmeaParser(self.stats, hold_s)
        self.last_sentences: list[bytes] = []

    def feed(self, data: bytes, rx_s: float) -> list[Fix]:
        out: list[Fix] = []
        sentences = self.splitter.feed(data)
        self.last_sentences = sentences
        for s in sentences:
            out += self.parser.push(s, rx_s)
        out += self.parser.poll(rx_s)
        return out

    def flush(self, rx_s: float = math.nan) -> list[Fix]:
        out: list[Fix] = []
        for s in self.splitter.flush():
            out += self.parser.push(s, rx_s)
        return out + self.parser.flush()


class NmeaReader:
    """A GPS receiver on a serial port, read in its own thread.

    `get_fixes()` / `get_sentences()` return what arrived since the last call
    (raw sentences as (receive monotonic s, text) for the raw log); each queue is
    bounded (`capacity`), overflow counted in `overflow`.
    """

    def __init__(self, port: str, baudrate: int = 9600, *, hold_s: float = 1.5,
                 capacity: int = 10000) -> None:
        self.decoder = NmeaDecoder(hold_s=hold_s)
        self.stats = self.decoder.stats
        self.capacity = int(capacity)
        self.overflow = 0
        self._fixes: collections.deque = collections.deque()
        self._sentences: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self.reader = SerialReader(port, baudrate, self._on_bytes, name="nmea-reader")
        self._poller = threading.Thread(target=self._poll_loop, name="nmea-poll", daemon=True)
        self._stop = threading.Event()

    def _put(self, q: collections.deque, items) -> None:
        for it in items:
            if len(q) >= self.capacity:
                self.overflow += 1
            else:
                q.append(it)

    def _on_bytes(self, data: bytes, rx_s: float) -> None:
        with self._lock:
            fixes = self.decoder.feed(data, rx_s)
            self._put(self._sentences, ((rx_s, s.decode("ascii", "replace"))
                                        for s in self.decoder.last_sentences))
            self._put(self._fixes, fixes)

    def _poll_loop(self) -> None:
        import time
        while not self._stop.wait(0.1):
            with self._lock:
                self._put(self._fixes, self.decoder.parser.poll(time.monotonic()))

    def get_fixes(self) -> list[Fix]:
        with self._lock:
            out = list(self._fixes)
            self._fixes.clear()
        return out

    def get_sentences(self) -> list[tuple[float, str]]:
        with self._lock:
            out = list(self._sentences)
            self._sentences.clear()
        return out

    def start(self) -> "NmeaReader":
        self.reader.start()
        self._poller.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.reader.stop()
        if self._poller.is_alive():
            self._poller.join(1.0)
        with self._lock:
            self._put(self._fixes, self.decoder.flush())

    def __enter__(self) -> "NmeaReader":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["Fix", "NmeaStats", "NmeaSplitter", "NmeaParser", "NmeaDecoder", "NmeaReader", "TALKERS"]
