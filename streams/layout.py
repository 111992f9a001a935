"""Byte layout of an ImageStreamIO 2.00 stream file.

The file is a 384-byte header (IMAGE_METADATA) followed by the data array,
the keyword table, the in-file semaphores, the semaphore bookkeeping arrays,
the process traces and, optionally, a circular buffer. Every block starts on
an 8-byte boundary. All integers are little-endian (x86-64).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

VERSION = b"2.00"
HEADER_SIZE = 384
SEM_T_SIZE = 32          # glibc sizeof(sem_t) on x86-64
KEYWORD_SIZE = 128
PROCTRACE_SIZE = 64
CB_RECORD_SIZE = 48
DEFAULT_NBKW = 50
DEFAULT_NSEM = 10
DEFAULT_NBPROCTRACE = 10
SEM_POST_CEILING = 10    # a writer posts every semaphore whose value is below this

# imagetype bit flags
CIRCULAR_BUFFER = 0x1
MATH_DATA = 0x2
IMG_RECV = 0x4
IMG_SENT = 0x8

# datatype code -> numpy dtype (little-endian)
DATATYPES = {
    1: np.dtype("<u1"),
    2: np.dtype("<i1"),
    3: np.dtype("<u2"),
    4: np.dtype("<i2"),
    5: np.dtype("<u4"),
    6: np.dtype("<i4"),
    7: np.dtype("<u8"),
    8: np.dtype("<i8"),
    9: np.dtype("<f4"),
    10: np.dtype("<f8"),
    11: np.dtype("<c8"),
    12: np.dtype("<c16"),
    13: np.dtype("<f2"),
}
DATATYPE_NAMES = {
    1: "UINT8", 2: "INT8", 3: "UINT16", 4: "INT16", 5: "UINT32", 6: "INT32",
    7: "UINT64", 8: "INT64", 9: "FLOAT", 10: "DOUBLE", 11: "COMPLEX_FLOAT",
    12: "COMPLEX_DOUBLE", 13: "HALF",
}
_CODE_OF = {dt: code for code, dt in DATATYPES.items()}

# IMAGE_METADATA as a numpy structured type with explicit offsets.
HEADER_DTYPE = np.dtype({
    "names": [
        "version", "name", "naxis", "size", "nelement", "datatype", "imagetype",
        "creationtime", "lastaccesstime", "atime", "writetime", "creatorPID",
        "ownerPID", "shared", "inode", "location", "status", "flag", "logflag",
        "sem", "NBproctrace", "cnt0", "cnt1", "cnt2", "write", "NBkw", "CBsize",
        "CBindex", "CBcycle", "imdatamemsize", "cudaMemHandle",
    ],
    "formats": [
        "S32", "S80", "<u1", ("<u4", 3), "<u8", "<u1", "<u8",
        ("<i8", 2), ("<i8", 2), ("<i8", 2), ("<i8", 2), "<i4",
        "<i4", "<u1", "<u8", "<i1", "<u1", "<u8", "<u1",
        "<u2", "<u2", "<u8", "<u8", "<u8", "<u1", "<u2", "<u4",
        "<u4", "<u8", "<u8", ("V1", 64),
    ],
    "offsets": [
        0, 32, 112, 116, 128, 136, 144,
        152, 168, 184, 200, 216,
        220, 224, 232, 240, 241, 248, 256,
        258, 260, 264, 272, 280, 288, 290, 292,
        296, 304, 312, 320,
    ],
    "itemsize": HEADER_SIZE,
})

# Offsets of the fields the hot path touches directly.
OFF_ATIME = 184
OFF_WRITETIME = 200
OFF_CNT0 = 264
OFF_CNT1 = 272
OFF_WRITE = 288
OFF_CBINDEX = 296
OFF_CBCYCLE = 304

KEYWORD_DTYPE = np.dtype({
    "names": ["name", "type", "value", "cnt", "comment"],
    "formats": ["S16", "S1", ("V1", 16), "<u8", "S80"],
    "offsets": [0, 16, 24, 40, 48],
    "itemsize": KEYWORD_SIZE,
})

CB_RECORD_DTYPE = np.dtype({
    "names": ["cnt0", "cnt1", "atime", "writetime"],
    "formats": ["<u8", "<u8", ("<i8", 2), ("<i8", 2)],
    "offsets": [0, 8, 16, 32],
    "itemsize": CB_RECORD_SIZE,
})
CB_RECORD_STRUCT = struct.Struct("<QQqqqq")
"""The same record packed in one call (cnt0, cnt1, atime s, ns, writetime s, ns)."""
assert CB_RECORD_STRUCT.size <= CB_RECORD_SIZE


def align8(n: int) -> int:
    """Round ``n`` bytes up to the next multiple of 8."""
    return (n + 7) & ~7


MAX_STREAM_BYTES = 1 << 46
"""Largest frame data (with its circular buffer) a stream may hold, 64 TiB: larger
headers are corrupt (their sizes would overflow the offsets)."""


def datatype_code(dtype) -> int:
    """ImageStreamIO datatype code of a numpy dtype.

    Raises
    ------
    TypeError
        If the dtype has no ImageStreamIO equivalent.
    """
    dt = np.dtype(dtype).newbyteorder("<")
    try:
        return _CODE_OF[dt]
    except KeyError:
        supported = ", ".join(str(d) for d in DATATYPES.values())
        raise TypeError(f"unsupported datatype {np.dtype(dtype)}; supported: {supported}") from None


@dataclass(frozen=True)
class Layout:
    """Offsets (bytes from the start of the file) of every block of a stream."""

    shape: tuple            # numpy shape, slowest axis first
    dtype: np.dtype
    nbkw: int
    nsem: int
    nbproctrace: int
    cbsize: int
    data: int
    keywords: int
    semaphores: int
    semlog: int
    sem_read_pid: int
    sem_write_pid: int
    semctrl: int
    semstatus: int
    proctrace: int
    cb_records: int
    cb_frames: int
    file_size: int

    @property
    def nelement(self) -> int:
        return math.prod(self.shape)     # Python ints: np.prod wraps at 2^63

    @property
    def frame_bytes(self) -> int:
        return self.nelement * self.dtype.itemsize

    @property
    def naxis(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> tuple:
        """ImageStreamIO ``size[3]``: fastest axis first, unused axes 0."""
        rev = tuple(reversed(self.shape))
        return rev + (0,) * (3 - len(rev))


def compute_layout(shape, dtype, nbkw: int = DEFAULT_NBKW, nsem: int = DEFAULT_NSEM,
                   nbproctrace: int = DEFAULT_NBPROCTRACE, cbsize: int = 0) -> Layout:
    """Compute the block offsets and the file size of a stream.

    Parameters
    ----------
    shape : tuple of int
        Numpy shape of one frame, 1 to 3 axes, slowest first (``(ny, nx)``).
    dtype : numpy dtype
        Element type; must be one of :data:`DATATYPES`.
    nbkw, nsem, nbproctrace, cbsize : int
        Keyword slots, semaphores, process-trace slots and circular-buffer
        frames.
    """
    shape = tuple(int(s) for s in shape)
    if not 1 <= len(shape) <= 3:
        raise ValueError(f"a stream has 1 to 3 axes, got shape {shape}")
    if any(s < 1 for s in shape):
        raise ValueError(f"every axis must have at least one element, got shape {shape}")
    if any(s > 0xFFFFFFFF for s in shape):
        raise ValueError(f"axis longer than uint32 in shape {shape}")
    dt = np.dtype(dtype).newbyteorder("<")
    datatype_code(dt)
    if not 0 <= nbkw <= 0xFFFF:
        raise ValueError(f"nbkw must be 0..65535, got {nbkw}")
    if not 1 <= nsem <= 0xFFFF:
        raise ValueError(f"nsem must be 1..65535, got {nsem}")
    if cbsize < 0:
        raise ValueError(f"cbsize must be >= 0, got {cbsize}")
    frame_bytes = math.prod(shape) * dt.itemsize
    if frame_bytes * (1 + max(int(cbsize), 0)) > MAX_STREAM_BYTES:
        raise ValueError(f"shape {shape} of {dt} with {cbsize} circular-buffer frames needs "
                         f"{frame_bytes * (1 + cbsize)} bytes, more than a stream may hold "
                         f"({MAX_STREAM_BYTES})")
    off = HEADER_SIZE
    data = off
    off = align8(off + frame_bytes)
    keywords = off
    off = align8(off + nbkw * KEYWORD_SIZE)
    semaphores = off
    off += nsem * SEM_T_SIZE
    semlog = off
    off = align8(off + SEM_T_SIZE)
    # each block's start rounded up to 8, not the arrays inside one (semReadPID and
    # semWritePID are one block, semctrl and semstatus another, the frame records and
    # the buffer frames the last): an odd `sem` moves nothing by 4 bytes, and nothing
    # pads the end of the file
    sem_read_pid = off
    sem_write_pid = off + 4 * nsem
    off = align8(sem_write_pid + 4 * nsem)
    semctrl = off
    semstatus = off + 4 * nsem
    off = align8(semstatus + 4 * nsem)
    proctrace = off
    off = off + nbproctrace * PROCTRACE_SIZE
    cb_records = cb_frames = off
    if cbsize > 0:
        cb_records = align8(off)
        cb_frames = cb_records + cbsize * CB_RECORD_SIZE
        off = cb_frames + cbsize * frame_bytes
    return Layout(shape, dt, nbkw, nsem, nbproctrace, cbsize, data, keywords, semaphores,
                  semlog, sem_read_pid, sem_write_pid, semctrl, semstatus, proctrace,
                  cb_records, cb_frames, off)


def layout_from_header(hdr) -> Layout:
    """Layout implied by a parsed header record (a HEADER_DTYPE scalar)."""
    naxis = int(hdr["naxis"])
    if not 1 <= naxis <= 3:
        raise ValueError(f"naxis is {naxis}, expected 1..3")
    code = int(hdr["datatype"])
    if code not in DATATYPES:
        raise TypeError(f"unsupported datatype code {code}")
    size = [int(s) for s in hdr["size"][:naxis]]
    shape = tuple(reversed(size))
    return compute_layout(shape, DATATYPES[code], nbkw=int(hdr["NBkw"]), nsem=int(hdr["sem"]),
                          nbproctrace=int(hdr["NBproctrace"]), cbsize=int(hdr["CBsize"]))
