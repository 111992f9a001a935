"""A small, dependency-free FITS image writer and reader (numpy only).

Written from the FITS standard, version 4.0 (Pence et al. 2010, A&A 524, A42,
and the IAU FITS Working Group's document): a file is a sequence of header
data units (HDUs); each header is a sequence of 80-character ASCII cards
ending with ``END``, padded with spaces to a multiple of 2880 bytes; each
data array follows its header in big-endian order, padded with zero bytes to
a multiple of 2880 bytes.

:func:`write_fits` writes a primary HDU (with or without an image) and any
number of ``IMAGE`` extensions; :func:`read_fits` reads them back, and also
reads simple image files written by other tools.

Supported pixel types (numpy dtype -> BITPIX, BZERO)::

    uint8   ->   8            int8    ->   8, BZERO = -128
    int16   ->  16            uint16  ->  16, BZERO = 32768
    int32   ->  32            uint32  ->  32, BZERO = 2147483648
    int64   ->  64            uint64  ->  64, BZERO = 9223372036854775808
    float32 -> -32            float64 -> -64

The unsigned (and ``int8``) types are stored as the standard prescribes
(section 5.3): the physical value minus BZERO, in the signed (unsigned for
8 bits) integer type of the same width, with BSCALE = 1. For these offsets
the conversion is exact: it is the same as flipping the most significant
bit.

Header values may be ``int``, ``float``, ``bool``, ``str`` or ``None`` (an
undefined value), or a ``(value, comment)`` tuple. Keys are 1 to 8
characters from ``A-Z 0-9 - _``. ``COMMENT`` and ``HISTORY`` take a string
that is written as commentary cards (one per line, split at 72 characters).
Not supported: long-string ``CONTINUE`` cards on writing (they are joined on
reading), ``HIERARCH``, tables (read back as headers only), checksums,
BLANK (no replacement of undefined integer pixels).
"""

from __future__ import annotations

import math
import os
import re
import secrets
from pathlib import Path

import numpy as np

__all__ = ["write_fits", "read_fits", "format_card", "is_valid_key", "Header", "BLOCK", "CARD"]

BLOCK = 2880
"""Bytes in one FITS logical record."""
CARD = 80
"""Bytes in one header card."""

_KEY_RE = re.compile(r"^[A-Z0-9_-]{1,8}$")
_INT_RE = re.compile(r"^[+-]?\d+$")
_FLOAT_RE = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([EeDd][+-]?\d+)?$")
_COMMENTARY = ("COMMENT", "HISTORY")

# dtype (kind, itemsize) -> (BITPIX, BZERO or None)
_DTYPES = {
    ("u", 1): (8, None),
    ("i", 1): (8, -128),
    ("i", 2): (16, None),
    ("u", 2): (16, 32768),
    ("i", 4): (32, None),
    ("u", 4): (32, 2147483648),
    ("i", 8): (64, None),
    ("u", 8): (64, 9223372036854775808),
    ("f", 4): (-32, None),
    ("f", 8): (-64, None),
}
# BITPIX -> stored big-endian dtype
_STORED = {8: ">u1", 16: ">i2", 32: ">i4", 64: ">i8", -32: ">f4", -64: ">f8"}
# (BITPIX, BZERO) -> physical dtype for the exact integer offsets
_OFFSET_TYPES = {
    (8, -128): np.int8,
    (16, 32768): np.uint16,
    (32, 2147483648): np.uint32,
    (64, 9223372036854775808): np.uint64,
}
_CHUNK_ELEMENTS = 1 << 20  # data are converted to big-endian this many pixels at a time


def _is_structural(key: str) -> bool:
    """True for the keys that write_fits derives from the data itself."""
    if key in ("SIMPLE", "XTENSION", "BITPIX", "NAXIS", "EXTEND", "PCOUNT", "GCOUNT",
               "BZERO", "BSCALE", "EXTNAME", "END", "GROUPS", "CONTINUE"):
        return True
    return key.startswith("NAXIS") and key[5:].isdigit()


def is_valid_key(key) -> bool:
    """True when ``key`` can be written by :func:`write_fits` (1-8 chars of A-Z 0-9 - _,
    not a structural key such as BITPIX, NAXISn, BZERO or EXTNAME)."""
    return isinstance(key, str) and bool(_KEY_RE.match(key)) and not _is_structural(key)


def format_card(key: str, value=None, comment: str | None = None) -> str:
    """The 80-character card :func:`write_fits` would write for ``key = value / comment``.

    Use it to check a user key and value before collecting data for a file
    (for COMMENT and HISTORY it returns the first commentary card).

    Raises
    ------
    ValueError
        ``key`` is invalid or reserved, or ``value`` cannot be represented.
    """
    if not is_valid_key(key):
        raise ValueError(f"FITS header key {key!r} is invalid or reserved")
    if key in _COMMENTARY:
        return _commentary_cards(key, value)[0]
    return _card(key, value, comment)


class Header(dict):
    """A header as ``{key: value}``, with the card comments in ``comments``.

    Attributes
    ----------
    comments : dict
        ``{key: comment}`` for the cards that had a comment.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.comments = {}


# ---------------------------------------------------------------------- cards
def _check_text(key: str, text: str, what: str) -> None:
    if not all(" " <= ch <= "~" for ch in text):
        raise ValueError(f"FITS header key {key}: {what} {text!r} has characters outside "
                         f"printable ASCII (0x20-0x7E)")


def _format_float(key: str, v: float) -> str:
    if not math.isfinite(v):
        raise ValueError(f"FITS header key {key}: value {v!r} is not finite (FITS has no "
                         f"NaN or Inf header values)")
    text = repr(v).upper()  # shortest round-tripping form, e.g. '0.1', '1E-05', '1E+16'
    mant, e, exp = text.partition("E")
    if not e:
        return text  # repr of a finite float without exponent always has a '.'
    if "." not in mant:
        mant += ".0"
    return f"{mant}E{int(exp):+03d}"


def _format_value(key: str, value):
    """The value field of a card (right- or left-justified as fixed format asks)."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return f"{'T' if value else 'F':>20}"
    if isinstance(value, (int, np.integer)):
        text = str(int(value))
        if len(text) > 20:
            raise ValueError(f"FITS header key {key}: integer {text} has more than 20 digits")
        return f"{text:>20}"
    if isinstance(value, (float, np.floating)):
        return f"{_format_float(key, float(value)):>20}"
    if isinstance(value, str):
        _check_text(key, value, "string value")
        quoted = "'" + value.replace("'", "''").ljust(8) + "'"
        if len(quoted) > CARD - 10:
            raise ValueError(f"FITS header key {key}: string value is {len(value)} characters, "
                             f"too long for one card (at most 68 after doubling quotes; "
                             f"CONTINUE cards are not written)")
        return f"{quoted:<20}"
    raise ValueError(f"FITS header key {key}: unsupported value type {type(value).__name__} "
                     f"(use int, float, bool, str or None)")


def _card(key: str, value=None, comment: str | None = None) -> str:
    """One 80-character value card ``KEY     = value / comment``."""
    text = f"{key:<8}= {_format_value(key, value)}"
    if comment:
        _check_text(key, comment, "comment")
        text = (text + " / " + comment)[:CARD]  # long comments are truncated
    return text.ljust(CARD)


def _commentary_cards(key: str, text: str) -> list:
    if not isinstance(text, str):
        raise ValueError(f"FITS header key {key}: commentary value must be a str")
    cards = []
    for line in text.split("\n"):
        _check_text(key, line, "text")
        pieces = [line[i:i + CARD - 8] for i in range(0, len(line), CARD - 8)] or [""]
        cards += [f"{key:<8}{p}".ljust(CARD) for p in pieces]
    return cards


def _user_cards(header) -> list:
    cards = []
    for key, value in (header or {}).items():
        if not isinstance(key, str) or not _KEY_RE.match(key):
            raise ValueError(f"FITS header key {key!r} is invalid: keys are 1 to 8 characters "
                             f"from A-Z, 0-9, '-' and '_' (upper case)")
        if _is_structural(key):
            raise ValueError(f"FITS header key {key} is reserved: write_fits derives it from "
                             f"the data and the extension name")
        comment = None
        if isinstance(value, tuple):
            if len(value) != 2:
                raise ValueError(f"FITS header key {key}: a tuple value must be "
                                 f"(value, comment)")
            value, comment = value
            if comment is not None and not isinstance(comment, str):
                raise ValueError(f"FITS header key {key}: comment must be a str")
        if key in _COMMENTARY:
            cards += _commentary_cards(key, value)
        else:
            cards.append(_card(key, value, comment))
    return cards


def _pixel_format(data: np.ndarray, where: str):
    try:
        return _DTYPES[(data.dtype.kind, data.dtype.itemsize)]
    except KeyError:
        raise ValueError(f"{where}: dtype {data.dtype} is not supported (uint8, int8, int16, "
                         f"uint16, int32, uint32, int64, uint64, float32, float64)") from None


def _hdu_header(index: int, extname, data, header) -> bytes:
    where = "primary HDU" if index == 0 else f"HDU {index}"
    if extname is not None:
        if not isinstance(extname, str):
            raise ValueError(f"{where}: extname must be a str or None")
        where += f" ({extname})"
    if data is None:
        bitpix, bzero, axes = 8, None, []
    else:
        if data.ndim == 0:
            raise ValueError(f"{where}: a 0-d array cannot be stored (FITS NAXIS = 0 means "
                             f"no data); reshape it to (1,)")
        if data.ndim > 999:
            raise ValueError(f"{where}: {data.ndim} axes, FITS allows at most 999")
        bitpix, bzero = _pixel_format(data, where)
        axes = list(reversed(data.shape))  # NAXIS1 is the fastest-varying (last numpy) axis
    if index == 0:
        cards = [_card("SIMPLE", True, "conforms to FITS standard")]
    else:
        cards = [_card("XTENSION", "IMAGE", "image extension")]
    cards.append(_card("BITPIX", bitpix, "bits per data value (negative: IEEE float)"))
    cards.append(_card("NAXIS", len(axes), "number of data axes"))
    for i, n in enumerate(axes, 1):
        cards.append(_card(f"NAXIS{i}", int(n), f"length of data axis {i}"))
    if index == 0:
        cards.append(_card("EXTEND", True, "file may contain extensions"))
    else:
        cards.append(_card("PCOUNT", 0, "no parameters"))
        cards.append(_card("GCOUNT", 1, "one data group"))
    if bzero is not None:
        cards.append(_card("BZERO", bzero, "physical = stored + BZERO"))
        cards.append(_card("BSCALE", 1, "no scaling"))
    if extname is not None:
        cards.append(_card("EXTNAME", extname, "extension name"))
    try:
        cards += _user_cards(header)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    cards.append("END".ljust(CARD))
    text = "".join(cards)
    text += " " * (-len(text) % BLOCK)
    return text.encode("ascii")


def _write_data(f, data: np.ndarray) -> int:
    """Write ``data`` big-endian (with the BZERO offset applied); return bytes written."""
    bitpix, bzero = _DTYPES[(data.dtype.kind, data.dtype.itemsize)]
    flat = np.ravel(data, order="C")
    native = data.dtype.newbyteorder("=")
    width = data.dtype.itemsize
    written = 0
    for start in range(0, flat.size, _CHUNK_ELEMENTS):
        chunk = flat[start:start + _CHUNK_ELEMENTS].astype(native, copy=False)
        if bzero is None:
            out = chunk.astype(_STORED[bitpix])
        else:
            # physical - BZERO in the stored type has the bit pattern of the
            # physical value with its most significant bit flipped
            bits = chunk.view(f"u{width}") ^ np.array(1 << (8 * width - 1), f"u{width}")
            out = bits.astype(f">u{width}")
        f.write(np.ascontiguousarray(out).view(np.uint8).data)
        written += out.nbytes
    return written


def write_fits(path, hdus) -> Path:
    """Write images and headers to a FITS file, atomically.

    The file is written under a temporary name in the same directory, synced,
    then renamed onto ``path``, so a reader sees the old file or the complete
    new one, never a partial file. Every header is checked before anything
    is written.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (its directory must exist).
    hdus : list of (str or None, numpy.ndarray or None, dict or None)
        ``(extname, data, header)`` per HDU. The first is the primary HDU
        (``data`` may be None for an empty primary); the others are written
        as IMAGE extensions with ``EXTNAME = extname`` (omitted when None).
        Numpy shape ``(n, ny, nx)`` gives NAXIS1 = nx, NAXIS2 = ny,
        NAXIS3 = n. ``header`` maps keys to values or ``(value, comment)``.

    Returns
    -------
    pathlib.Path
        The path written.

    Raises
    ------
    ValueError
        An unsupported dtype, a 0-d array, an invalid or reserved key (the
        message names it), a value that cannot be represented (non-finite
        float, non-ASCII or over-long string, unsupported type).
    OSError
        The file could not be written (nothing is left behind).
    """
    path = Path(path)
    hdus = list(hdus)
    if not hdus:
        raise ValueError("write_fits: at least one HDU (the primary) is needed")
    prepared = []
    for i, hdu in enumerate(hdus):
        if not isinstance(hdu, (tuple, list)) or len(hdu) != 3:
            raise ValueError(f"HDU {i}: expected (extname, data, header), got {hdu!r:.60}")
        extname, data, header = hdu
        if data is not None:
            data = np.asarray(data)
        if header is not None and not isinstance(header, dict):
            raise ValueError(f"HDU {i}: header must be a dict or None")
        prepared.append((_hdu_header(i, extname, data, header), data))

    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except FileNotFoundError:
        if path.parent.is_dir():       # /proc, say: a folder where no file can be made
            raise FileNotFoundError(f"{path}: no file can be made in {path.parent}; "
                                    "nothing written") from None
        raise FileNotFoundError(f"{path}: its folder {path.parent} no longer exists; "
                                "nothing written") from None
    except OSError as exc:
        raise OSError(exc.errno, f"{path}: cannot write in {path.parent} ({exc.strerror}); "
                                 "nothing written") from None
    try:
        with os.fdopen(fd, "wb") as f:
            for head, data in prepared:
                f.write(head)
                if data is not None and data.size:
                    n = _write_data(f, data)
                    f.write(b"\0" * (-n % BLOCK))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


# ---------------------------------------------------------------------- reading
def _parse_string(rest: str):
    """Parse a quoted string at the start of ``rest``; return (value, remainder) or None."""
    out = []
    i = 1
    while i < len(rest):
        ch = rest[i]
        if ch == "'":
            if i + 1 < len(rest) and rest[i + 1] == "'":
                out.append("'")
                i += 2
                continue
            return "".join(out).rstrip(), rest[i + 1:]
        out.append(ch)
        i += 1
    return None


def _parse_value(text: str):
    t = text.strip()
    if not t:
        return None
    if t == "T":
        return True
    if t == "F":
        return False
    if _INT_RE.match(t):
        return int(t)
    if _FLOAT_RE.match(t):
        return float(t.replace("D", "E").replace("d", "e"))
    if t.startswith("(") and t.endswith(")"):
        parts = t[1:-1].split(",")
        if len(parts) == 2:
            try:
                return complex(float(parts[0].replace("D", "E")), float(parts[1].replace("D", "E")))
            except ValueError:
                pass
    return t  # something non-standard: keep the text


def _parse_card(card: str, fname: str):
    """Return (key, value, comment, is_value_card) of one card."""
    key = card[:8].rstrip()
    if card[8:10] != "= " or key in _COMMENTARY or key == "":
        return key, card[8:].rstrip(), None, False
    rest = card[10:].lstrip()
    if rest.startswith("'"):
        parsed = _parse_string(rest)
        if parsed is None:
            raise ValueError(f"{fname}: malformed header card for {key}: string value has "
                             f"no closing quote")
        value, rest = parsed
        comment = rest.partition("/")[2].strip() or None
        return key, value, comment, True
    vtext, slash, comment = rest.partition("/")
    return key, _parse_value(vtext), (comment.strip() or None) if slash else None, True


def _read_exact(f, n: int) -> bytes:
    buf = f.read(n)
    return buf if buf is not None else b""


def _read_header(f, fname: str, primary: bool):
    """Read header blocks up to END; return list of (key, value, comment, is_value) or None at EOF."""
    cards = []
    first = True
    while True:
        block = _read_exact(f, BLOCK)
        if first and not block:
            if primary:
                raise ValueError(f"{fname}: not a FITS file (the file is empty)")
            return None
        if len(block) < BLOCK:
            if first and not primary and not block.startswith(b"XTENSION="):
                return None  # trailing bytes shorter than a block: ignored
            raise ValueError(f"{fname}: truncated FITS file: it ends inside a header, before "
                             f"the END card ({len(block)} bytes of the last 2880-byte block)")
        try:
            text = block.decode("ascii")
        except UnicodeDecodeError:
            if first and primary:
                raise ValueError(f"{fname}: not a FITS file (the first block is not "
                                 f"ASCII header cards)") from None
            if first:
                return None  # not an extension: trailing data after the last HDU, ignored
            raise ValueError(f"{fname}: corrupt FITS header (non-ASCII bytes)") from None
        if first:
            if primary and not text.startswith("SIMPLE  ="):
                raise ValueError(f"{fname}: not a FITS file (does not start with "
                                 f"'SIMPLE  =')")
            if not primary and not text.startswith("XTENSION="):
                return None  # special records after the last HDU: ignored
            first = False
        for i in range(0, BLOCK, CARD):
            card = text[i:i + CARD]
            if card[:8] == "END     ":
                return cards
            cards.append(_parse_card(card, fname))


def _build_header(cards) -> Header:
    h = Header()
    commentary = {}
    last_key = None
    for key, value, comment, is_value in cards:
        if not is_value:
            if key in _COMMENTARY:
                commentary.setdefault(key, []).append(value)
            elif key == "CONTINUE" and last_key is not None and isinstance(h[last_key], str) \
                    and h[last_key].endswith("&"):
                parsed = _parse_string(value.lstrip()) if value.lstrip().startswith("'") else None
                if parsed is not None:
                    h[last_key] = h[last_key][:-1] + parsed[0]
                    continue
            last_key = None
            continue
        h[key] = value
        if comment:
            h.comments[key] = comment
        last_key = key
    for key, lines in commentary.items():
        h[key] = "\n".join(lines)
    return h


def _decode_image(raw: np.ndarray, bitpix: int, bzero, bscale) -> np.ndarray:
    """Big-endian stored pixels -> native physical values."""
    if not raw.dtype.isnative:  # swap in place to native order: no second copy
        raw.byteswap(inplace=True)
        raw = raw.view(raw.dtype.newbyteorder())
    data = raw
    if bscale == 1 and bzero == 0:
        return data
    if bscale == 1:
        for (bp, off), phys in _OFFSET_TYPES.items():
            if bp == bitpix and bzero == off:
                width = data.dtype.itemsize
                flip = np.array(1 << (8 * width - 1), f"u{width}")
                return (data.view(f"u{width}") ^ flip).view(phys)
    return data.astype(np.float64) * float(bscale) + float(bzero)


def read_fits(path) -> list:
    """Read every HDU of a FITS file.

    Reads what :func:`write_fits` writes, and simple image files from other
    tools (free-format values, ``D`` exponents, commentary and ``CONTINUE``
    cards, BSCALE/BZERO scaling). Bytes after the last HDU that do not start
    an extension are ignored, as is a missing zero padding after the last
    data array.

    Parameters
    ----------
    path : str or os.PathLike
        The FITS file.

    Returns
    -------
    list of (str or None, numpy.ndarray or None, Header)
        ``(extname, data, header)`` per HDU, the primary first. ``data`` is
        in native byte order with numpy shape ``(NAXISn, ..., NAXIS1)``;
        BZERO/BSCALE are applied: the standard integer offsets give uint16,
        uint32, uint64 or int8 exactly, any other scaling gives float64.
        ``header`` (a dict) holds the other cards' values (COMMENT and
        HISTORY lines joined with newlines), their comments in
        ``header.comments``; the structural keys (SIMPLE, XTENSION, BITPIX,
        NAXISn, EXTEND, PCOUNT, GCOUNT, BZERO, BSCALE, EXTNAME) are left
        out. HDUs that are not images (tables, random groups) are returned
        with ``data = None`` and their full header.

    Raises
    ------
    ValueError
        The file is not FITS, is truncated, or has an inconsistent header;
        the message names the file.
    OSError
        The file cannot be opened.
    """
    fname = os.fspath(path)
    out = []
    with open(fname, "rb") as f:
        index = 0
        while True:
            cards = _read_header(f, fname, primary=(index == 0))
            if cards is None:
                break
            h = _build_header(cards)
            where = f"{fname}: HDU {index}"
            try:
                bitpix = h["BITPIX"]
                naxis = h["NAXIS"]
                axes = [h[f"NAXIS{i}"] for i in range(1, naxis + 1)] \
                    if isinstance(naxis, int) else None
            except KeyError as exc:
                raise ValueError(f"{where}: required key {exc.args[0]} missing") from None
            if bitpix not in _STORED or not isinstance(naxis, int) or not 0 <= naxis <= 999 \
                    or any(not isinstance(n, int) or n < 0 for n in axes):
                raise ValueError(f"{where}: invalid BITPIX {bitpix!r} or NAXIS {naxis!r} / "
                                 f"NAXISn {axes!r}")
            pcount = h.get("PCOUNT", 0)
            gcount = h.get("GCOUNT", 1)
            if not isinstance(pcount, int) or not isinstance(gcount, int) \
                    or pcount < 0 or gcount < 0:
                raise ValueError(f"{where}: invalid PCOUNT {pcount!r} or GCOUNT {gcount!r}")
            is_groups = index == 0 and naxis > 0 and axes[0] == 0 and h.get("GROUPS") is True
            npix = 0
            if naxis:
                npix = 1
                for n in (axes[1:] if is_groups else axes):
                    npix *= n
            nbytes = abs(bitpix) // 8 * gcount * (pcount + npix)
            xtension = h.get("XTENSION")
            is_image = not is_groups and (index == 0 or (isinstance(xtension, str)
                                                         and xtension.strip() == "IMAGE"))
            extname = h.get("EXTNAME")
            extname = extname if isinstance(extname, str) else None
            data = None
            if is_image:
                raw = np.empty(npix if naxis else 0, _STORED[bitpix])
                view = raw.view(np.uint8).data
                got = f.readinto(view) if raw.nbytes else 0
                while got and got < raw.nbytes:
                    more = f.readinto(view[got:])
                    if not more:
                        break
                    got += more
                if got < raw.nbytes:
                    raise ValueError(f"{where}: truncated FITS file: data has {got} of "
                                     f"{raw.nbytes} bytes")
                f.seek(nbytes - raw.nbytes + (-nbytes % BLOCK), os.SEEK_CUR)  # PCOUNT, padding
                if naxis:
                    data = _decode_image(raw, bitpix, h.get("BZERO", 0), h.get("BSCALE", 1))
                    data = data.reshape(tuple(reversed(axes)))
                for key in [k for k in h if _is_structural(k)]:
                    del h[key]
                    h.comments.pop(key, None)
            else:
                size = os.fstat(f.fileno()).st_size
                if f.tell() + nbytes > size:
                    raise ValueError(f"{where}: truncated FITS file: data needs {nbytes} bytes, "
                                     f"{size - f.tell()} left")
                f.seek(nbytes + (-nbytes % BLOCK), os.SEEK_CUR)
            out.append((extname, data, h))
            index += 1
    return out
