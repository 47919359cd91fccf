"""The `t x y p` text of IJRR's events.txt, parsed and written with vectorised numpy.

Python's per-line parsing manages about 1 M lines/s; a 60 s IJRR sequence has
20-100 M. So the parser works on bytes, in chunks small enough for the CPU's cache.
IJRR's own layout takes a fast path that finds every separator with one pass and
reads each number from the 8 bytes before its separator as one uint64 (SWAR: 8
digits at a time). Other layouts of blanks and decimals take a per-byte path that
finds the tokens and turns each column into numbers with gathers and a dot product
with powers of ten. Timestamps are parsed from their decimal text (seconds with
any number of decimals) and rounded half-up to whole microseconds exactly: no
float ever holds them. Lines with anything but digits, dots and blanks (a sign, an
exponent, a word) go to an exact per-line path that either parses them or names
the line that is not a number.
"""

from __future__ import annotations

from decimal import ROUND_HALF_UP, Decimal, InvalidOperation
from pathlib import Path
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from pepnet.model.data.types import DataFileError, Events

CHUNK_BYTES = 1 << 19  # parse 512 KiB at a time: bounded memory, and the arrays stay in the CPU's cache

# Byte classes: 0 other, 1 digit, 2 dot, 3 blank, 4 newline.
_CLASS = np.zeros(256, dtype=np.uint8)
_CLASS[ord("0") : ord("9") + 1] = 1
_CLASS[ord(".")] = 2
_CLASS[[ord(" "), ord("\t"), ord("\r")]] = 3
_CLASS[ord("\n")] = 4
_POW10 = 10 ** np.arange(18, dtype=np.int64)
_BIG = int(np.iinfo(np.int64).max)
# The fast path: padding for both ends (so that no word runs off the buffer), the separators of a
# line, and the three steps that turn 8 digit bytes into their value.
_PAD = b"00000000"
_LF, _CRLF = np.frombuffer(b".   \n", np.uint8), np.frombuffer(b".   \r\n", np.uint8)
_ZEROS = np.uint64(0x3030303030303030)  # "00000000": a digit byte xor "0" is its value
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_STEPS = [
    (np.uint64(s), np.uint64(b), np.uint64(m))
    for s, b, m in (
        (10, 8, 0x00FF00FF00FF00FF),
        (100, 16, 0x0000FFFF0000FFFF),
        (10000, 32, 0x00000000FFFFFFFF),
    )
]


def parse_events(raw: bytes, source: str | Path, width: int, height: int) -> Events:
    """Parse events.txt content; errors name source, line and rule."""
    parts: list[Events] = []
    line0, begin, last_t = 0, 0, None
    while begin < len(raw):
        end = min(begin + CHUNK_BYTES, len(raw))
        if end < len(raw):  # cut after the last newline of the chunk
            cut = raw.rfind(b"\n", begin, end)
            end = cut + 1 if cut >= begin else (raw.find(b"\n", end) + 1 or len(raw))
        rows = int(np.count_nonzero(np.frombuffer(raw, np.uint8, end - begin, begin) == 10))
        columns = _parse_chunk(raw[begin:end], rows, source, line0)
        if len(columns.t):
            _check(columns, source, width, height, last_t)
            x, y, p = columns.x.astype(np.uint16), columns.y.astype(np.uint16), columns.p.astype(np.uint8)
            parts.append(Events(columns.t, x, y, p))
            last_t = int(columns.t[-1])
        line0 += rows
        begin = end
    if not parts:
        raise DataFileError(source, None, "empty file: no events")
    return Events.concatenate(parts)


class _Columns(NamedTuple):
    """Parsed, not yet checked columns (int64, so that out-of-range values survive) and their lines."""

    t: npt.NDArray[np.int64]
    x: npt.NDArray[np.int64]
    y: npt.NDArray[np.int64]
    p: npt.NDArray[np.int64]
    lines: npt.NDArray[np.int64]  # 1-based line number of each event


def _parse_chunk(raw: bytes, rows: int, source: str | Path, line0: int) -> _Columns:
    if not raw.endswith(b"\n"):  # the last line of a file may lack its newline
        raw += b"\n"
        rows += 1
    fast = _parse_regular(raw, rows, line0)
    return fast if fast is not None else _parse_irregular(np.frombuffer(raw, np.uint8), source, line0)


def _parse_regular(raw: bytes, rows: int, line0: int) -> _Columns | None:
    """The fast path, for IJRR's lines `S.F X Y P` with single blanks. None if the chunk is not like that.

    Every byte below "0" is a separator, and each line must hold exactly ". ␣ ␣ ␣ [\\r] \\n" among
    its digits: one flatnonzero finds them all and their bytes are checked against that pattern,
    so a line of any other layout goes to the general path instead of being misread. Then each
    number is read from the 8 bytes that end at its separator (or follow the dot), loaded as one
    little-endian uint64, 8 digits at a time (`_combine`).
    """
    b = np.frombuffer(_PAD + raw + _PAD, np.uint8)
    pattern = _CRLF if raw.endswith(b"\r\n") else _LF
    if rows == 0 or b.max() > ord("9"):  # a letter
        return None
    sep = np.flatnonzero(b < ord("0"))
    if len(sep) != len(pattern) * rows:
        return None
    sep = sep.reshape(rows, len(pattern))  # type: ignore[assignment]  # [R, 5 or 6]: . ␣ ␣ ␣ [\r] \n
    if not (b[sep] == pattern).all():
        return None
    dot, blank0, blank1, blank2 = sep[:, 0], sep[:, 1], sep[:, 2], sep[:, 3]
    start = np.concatenate([[len(_PAD)], sep[:-1, -1] + 1])
    n_seconds, n_x, n_y = dot - start, blank1 - blank0 - 1, blank2 - blank1 - 1
    # Up to 8 digits of seconds; x and y up to 4 digits each, and "X Y" within 8 bytes; p one digit.
    if not (_within(n_seconds, 1, 8) and _within(n_x, 1, 4) and _within(n_y, 1, 4)):
        return None
    if not (_within(n_x + n_y, 2, 7) and _within(sep[:, 4] - blank2, 2, 2)):
        return None
    # t: the 8 bytes before the dot (whole seconds, right-aligned), then ".d1..d7": rounding half-up
    # to whole microseconds needs only the first 7 decimals.
    words = _load(b, dot - 8, 2)
    decimals = np.minimum(blank0 - dot - 1, 7)
    seconds = _combine((words[:, 0] ^ _ZEROS) & _right_aligned(n_seconds))
    tenths = _combine((words[:, 1] ^ _ZEROS) & _after_separator(decimals))  # missing decimals are 0
    t = seconds * 1_000_000 + (tenths + 5) // 10
    # x and y: the 8 bytes before y's blank hold "X Y" right-aligned, the next 8 " P".
    words = _load(b, blank2 - 8, 2)
    x_then_y = words[:, 0] ^ _ZEROS
    x_digits = (x_then_y << (8 * n_y + 8).astype(np.uint64)) & _right_aligned(n_x)
    y_digits = x_then_y & _right_aligned(n_y)
    xy = _combine((x_digits >> np.uint64(32)) | y_digits, steps=2)  # x in bytes 0-3, y in 4-7
    p = ((words[:, 1] >> np.uint64(8)) & np.uint64(0xFF)).astype(np.int64) - ord("0")
    lines = np.arange(line0 + 1, line0 + 1 + rows, dtype=np.int64)
    return _Columns(t, xy & 0xFFFF, xy >> 32, p, lines)


def _within(v: npt.NDArray[np.int64], low: int, high: int) -> bool:
    return bool(v.min() >= low and v.max() <= high)


def _load(b: npt.NDArray[np.uint8], at: npt.NDArray[np.int64], words: int) -> npt.NDArray[np.uint64]:
    """[R, words] uint64: the 8 * words bytes from each b[at], little-endian (first byte lowest)."""
    view = np.ndarray((len(b) - 8 * words + 1,), f"V{8 * words}", b, strides=(1,))
    return view[at].view("<u8").reshape(len(at), words)


def _right_aligned(n: npt.NDArray[np.int64]) -> npt.NDArray[np.uint64]:
    """Masks of the last n (1..8) bytes of a word: digits that end it."""
    return np.left_shift(_ALL, (64 - 8 * n).astype(np.uint64))


def _after_separator(n: npt.NDArray[np.int64]) -> npt.NDArray[np.uint64]:
    """Masks of bytes 1..n (n 0..7) of a word: digits after its first byte."""
    return np.right_shift(_ALL, (56 - 8 * n).astype(np.uint64)) & ~np.uint64(0xFF)


def _combine(digits: npt.NDArray[np.uint64], steps: int = 3) -> npt.NDArray[np.int64]:
    """8 digit values per word, one a byte (first byte most significant) -> their number, 8 at a time.

    Each step joins neighbours: digit pairs into 2-digit values in 16 bits, those into 4-digit
    values in 32 bits, those into the 8-digit value (steps=2 stops at two 4-digit values, in
    bits 0-15 and 32-47).
    """
    for scale, shift, mask in _STEPS[:steps]:
        digits = (digits * scale + (digits >> shift)) & mask
    return digits.astype(np.int64)


def _parse_irregular(chunk: npt.NDArray[np.uint8], source: str | Path, line0: int) -> _Columns:
    """Any layout of blanks and decimals, still vectorised: tokens found per byte, digits gathered."""
    # Padding, so that fixed-width gathers never run off the end.
    b = np.concatenate([chunk, np.zeros(32, np.uint8)])
    cls = _CLASS[b]
    cls[-32:] = 3
    if np.any(cls == 0):
        return _parse_exotic(bytes(chunk), source, line0)
    token = (cls == 1) | (cls == 2)
    edge = np.diff(token.view(np.int8), prepend=np.int8(0))
    starts, ends = np.flatnonzero(edge == 1), np.flatnonzero(edge == -1)
    newlines = np.flatnonzero(cls == 4)
    lines = _rows(starts, newlines, source, line0)
    if len(lines) == 0:
        none = np.zeros(0, np.int64)
        return _Columns(none, none, none, none, none)
    s, e = starts.reshape(-1, 4), ends.reshape(-1, 4)
    dot = _find_dots(b, s, e, lines, source)
    x, y, p = (_integers(b, s[:, c], e[:, c]) for c in (1, 2, 3))
    return _Columns(_microseconds(b, s[:, 0], e[:, 0], dot), x, y, p, lines)


def _rows(starts, newlines, source, line0) -> npt.NDArray[np.int64]:
    """Check that every non-blank line holds 4 tokens; the 1-based line numbers of those lines."""
    line_of_token = np.searchsorted(newlines, starts)
    per_line = np.bincount(line_of_token, minlength=len(newlines))
    nonblank = np.flatnonzero(per_line)
    wrong = nonblank[per_line[nonblank] != 4]
    if len(wrong):
        raise DataFileError(source, line0 + int(wrong[0]) + 1, _columns_rule(int(per_line[wrong[0]])))
    return nonblank.astype(np.int64) + line0 + 1


def _find_dots(b, s, e, lines, source) -> npt.NDArray[np.int64]:
    """Position of the dot in each time token (its end if it has none); dots elsewhere are errors."""
    for c, name in ((1, "x"), (2, "y"), (3, "p")):
        width = int((e[:, c] - s[:, c]).max())
        k = np.arange(width)
        has_dot = np.any((b[s[:, c, None] + k] == 46) & (k < (e - s)[:, c, None]), axis=1)
        if np.any(has_dot):
            i = int(np.argmax(has_dot))
            text = bytes(b[s[i, c] : e[i, c]]).decode()
            raise DataFileError(source, int(lines[i]), f"non-numeric {name}: {text!r} is not an integer")
    length = e[:, 0] - s[:, 0]
    k = np.arange(int(length.max()))
    is_dot = (b[s[:, 0, None] + k] == 46) & (k < length[:, None])
    n_dots = is_dot.sum(axis=1)
    dot = np.where(n_dots == 1, np.argmax(is_dot, axis=1), length)
    bad = (n_dots > 1) | (length == n_dots) | (dot > 12)  # two dots, "." alone, or over 10^12 s
    if np.any(bad):
        i = int(np.argmax(bad))
        text = bytes(b[s[i, 0] : e[i, 0]]).decode()
        raise DataFileError(source, int(lines[i]), f"non-numeric t: {text!r} is not a time in seconds")
    return s[:, 0] + dot


def _digits_value(b, end, count, width: int) -> npt.NDArray[np.int64]:
    """Value of the `count` (<= width) decimal digits that end before b[end], right-aligned."""
    k = np.arange(width)
    d = b[end[:, None] - width + k].astype(np.int64) - 48
    d[k < (width - count)[:, None]] = 0
    return d @ _POW10[:width][::-1]


def _integers(b, s, e) -> npt.NDArray[np.int64]:
    """Unsigned integer tokens [s, e); tokens of over 9 digits saturate (they are out of range anyway)."""
    length = e - s
    width = int(min(length.max(), 9))
    value = _digits_value(b, e, np.minimum(length, width), width)
    return np.where(length > width, _BIG, value)


def _microseconds(b, s, e, dot) -> npt.NDArray[np.int64]:
    """Decimal seconds [s, e) with the dot at `dot` -> int64 us, rounded half-up from the 7th decimal."""
    whole = dot - s
    seconds = _digits_value(b, dot, whole, int(max(whole.max(), 1)))
    frac = np.clip(e - dot - 1, 0, 7)
    k = np.arange(7)
    d = b[(dot + 1)[:, None] + k].astype(np.int64) - 48
    d[k >= frac[:, None]] = 0
    return (seconds * 10_000_000 + d @ _POW10[:7][::-1] + 5) // 10


def _columns_rule(got: int) -> str:
    return f"missing or extra columns: expected 4 (t x y p), got {got}"


def _parse_exotic(raw: bytes, source: str | Path, line0: int) -> _Columns:
    """The exact per-line path, for text with signs, exponents or words in it."""
    rows: list[tuple[int, int, int, int, int]] = []
    for number, text in enumerate(raw.decode("utf-8", "replace").split("\n"), start=line0 + 1):
        fields = text.split()
        if not fields:
            continue
        if len(fields) != 4:
            raise DataFileError(source, number, _columns_rule(len(fields)))
        try:
            seconds = Decimal(fields[0])
            if not seconds.is_finite():
                raise InvalidOperation
            xyp = [int(f) for f in fields[1:]]
        except (InvalidOperation, ValueError):
            raise DataFileError(source, number, f"non-numeric value in {text.strip()!r}") from None
        micros = int((seconds * 1_000_000).to_integral_value(rounding=ROUND_HALF_UP))
        # Clip to int64 only: the range rules then reject what does not fit the sensor.
        t, x, y, p = (max(-1, min(v, _BIG)) for v in (micros, *xyp))
        rows.append((t, x, y, p, number))
    columns = np.array(rows, dtype=np.int64).reshape(-1, 5).T
    return _Columns(columns[0], columns[1], columns[2], columns[3], columns[4])


def _check(c: _Columns, source: str | Path, width: int, height: int, last_t: int | None) -> None:
    """The value rules: x and y inside the sensor, p 0 or 1, t non-decreasing (also across chunks).

    Each rule is first checked with a min or max over the chunk; only a broken one looks for its line.
    """
    for values, limit, name, what in ((c.x, width, "x", "column"), (c.y, height, "y", "row")):
        if values.min() < 0 or values.max() >= limit:
            i = int(np.argmax((values < 0) | (values >= limit)))
            rule = f"{name}={values[i]} outside the sensor: the {what} must be in 0..{limit - 1}"
            raise DataFileError(source, int(c.lines[i]), rule)
    if c.p.min() < 0 or c.p.max() > 1:
        i = int(np.argmax((c.p != 0) & (c.p != 1)))
        raise DataFileError(source, int(c.lines[i]), f"p={c.p[i]}: polarity must be 0 or 1")
    if c.t[0] < 0:
        raise DataFileError(source, int(c.lines[0]), f"negative timestamp t={c.t[0]} us")
    if last_t is not None and c.t[0] < last_t:
        raise DataFileError(source, int(c.lines[0]), _decreasing(int(c.t[0]), last_t))
    back = c.t[1:] < c.t[:-1]
    if back.any():
        i = int(np.argmax(back))
        raise DataFileError(source, int(c.lines[i + 1]), _decreasing(int(c.t[i + 1]), int(c.t[i])))


def _decreasing(t: int, before: int) -> str:
    return f"decreasing timestamps: t={t} us after t={before} us"


def format_events(events: Events) -> bytes:
    """The `t x y p` text (t in seconds with 6 decimals), built as a byte matrix, not line by line."""
    if len(events) and events.t[0] < 0:
        raise ValueError("events: t must be non-negative to be written as IJRR text")
    out = []
    for a in range(0, len(events), 1 << 20):
        ev = events[a : a + (1 << 20)]
        seconds, micros = np.divmod(ev.t, 1_000_000)
        blocks = [
            _digits(seconds),
            _const(len(ev), b"."),
            _digits(micros, pad=6),
            _const(len(ev), b" "),
            _digits(ev.x),
            _const(len(ev), b" "),
            _digits(ev.y),
            _const(len(ev), b" "),
            _digits(ev.p),
            _const(len(ev), b"\n"),
        ]
        chars = np.concatenate([c for c, _ in blocks], axis=1)
        keep = np.concatenate([m for _, m in blocks], axis=1)
        out.append(chars[keep].tobytes())
    return b"".join(out)


def _digits(v: npt.NDArray, pad: int = 1) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    """Decimal digits of non-negative integers, right-aligned in a [R, W] matrix, and which to keep."""
    v = np.asarray(v, dtype=np.int64)
    width = max(pad, len(str(int(v.max()))) if len(v) else 1)
    places = _POW10[:width][::-1]
    chars = ((v[:, None] // places) % 10 + 48).astype(np.uint8)
    ndigits = np.maximum(pad, 1 + np.sum(v[:, None] >= places[None, :-1], axis=1))
    return chars, np.arange(width) >= (width - ndigits)[:, None]


def _const(rows: int, char: bytes) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.bool_]]:
    return np.full((rows, 1), char[0], np.uint8), np.ones((rows, 1), bool)
