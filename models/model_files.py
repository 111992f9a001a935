"""The files a reconstructor is made of, and one sha256 over them.

An ONNX model may keep its tensors in external data files (a ``.data`` file
beside the ``.onnx``, named by each tensor's ``external_data`` ``location``),
which onnxruntime reads when it loads the model: such a model changes when
one of those files does, the ``.onnx`` unchanged. :func:`model_sha256` hashes
them with it. The locations are read from the ``.onnx``'s protobuf by a
minimal reader of the few fields that lead to tensors (the ``onnx`` package
is not one of rtcd's run-time dependencies); the file is mapped, not read
into memory, and the tensors' own bytes are skipped, not copied.
"""

from __future__ import annotations

import hashlib
import mmap
import os

from .errors import ModelError
from .metadata import file_sha256

__all__ = ["external_data_locations", "model_sha256"]

# onnx.proto's field numbers on the paths from a ModelProto to its TensorProtos
_MODEL_GRAPH, _MODEL_TRAINING_INFO, _MODEL_FUNCTIONS = 7, 20, 25
_TRAINING_GRAPHS = (1, 2)                     # initialization, algorithm
_FUNCTION_NODE = 7
_GRAPH_NODE, _GRAPH_INITIALIZER, _GRAPH_SPARSE_INITIALIZER = 1, 5, 15
_NODE_ATTRIBUTE = 5
_ATTR_TENSOR, _ATTR_GRAPH, _ATTR_TENSORS, _ATTR_GRAPHS = 5, 6, 10, 11
_ATTR_SPARSE_TENSOR, _ATTR_SPARSE_TENSORS = 22, 23
_SPARSE_VALUES, _SPARSE_INDICES = 1, 2
_TENSOR_EXTERNAL_DATA, _TENSOR_DATA_LOCATION = 13, 14
_ENTRY_KEY, _ENTRY_VALUE = 1, 2
_EXTERNAL = 1                                 # TensorProto.DataLocation.EXTERNAL

_CHILDREN = {
    "model": {_MODEL_GRAPH: "graph", _MODEL_TRAINING_INFO: "training",
              _MODEL_FUNCTIONS: "function"},
    "training": dict.fromkeys(_TRAINING_GRAPHS, "graph"),
    "function": {_FUNCTION_NODE: "node"},
    "graph": {_GRAPH_NODE: "node", _GRAPH_INITIALIZER: "tensor",
              _GRAPH_SPARSE_INITIALIZER: "sparse"},
    "node": {_NODE_ATTRIBUTE: "attribute"},
    "attribute": {_ATTR_TENSOR: "tensor", _ATTR_TENSORS: "tensor", _ATTR_GRAPH: "graph",
                  _ATTR_GRAPHS: "graph", _ATTR_SPARSE_TENSOR: "sparse",
                  _ATTR_SPARSE_TENSORS: "sparse"},
    "sparse": {_SPARSE_VALUES: "tensor", _SPARSE_INDICES: "tensor"},
}
"""For each message type, its fields that hold messages on the way to a tensor."""

_MAX_DEPTH = 64                               # subgraphs in subgraphs: far past any model


class _NotProtobuf(ValueError):
    pass


def _varint(buf, pos: int, end: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= end or shift > 63:
            raise _NotProtobuf("truncated or overlong varint")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, pos
        shift += 7


def _fields(buf, start: int, end: int):
    """(field number, wire type, value) of a message's fields in buf[start:end]; the
    value of a length-delimited field is its (start, end), not its bytes."""
    pos = start
    while pos < end:
        key, pos = _varint(buf, pos, end)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise _NotProtobuf("field number 0")
        if wire == 0:
            value, pos = _varint(buf, pos, end)
        elif wire == 1:
            value, pos = None, pos + 8
        elif wire == 5:
            value, pos = None, pos + 4
        elif wire == 2:
            length, pos = _varint(buf, pos, end)
            value, pos = (pos, pos + length), pos + length
        else:       # groups (3, 4) are not in onnx.proto; 6, 7 do not exist
            raise _NotProtobuf(f"wire type {wire}")
        if pos > end:
            raise _NotProtobuf("a field runs past its message")
        yield number, wire, value


def _tensor_location(buf, start: int, end: int) -> str | None:
    location, external = None, False
    for number, wire, value in _fields(buf, start, end):
        if number == _TENSOR_DATA_LOCATION and wire == 0:
            external = value == _EXTERNAL
        elif number == _TENSOR_EXTERNAL_DATA and wire == 2:
            key = text = None
            for n, w, v in _fields(buf, *value):
                if w == 2 and n in (_ENTRY_KEY, _ENTRY_VALUE):
                    s = bytes(buf[v[0]:v[1]]).decode("utf-8", "replace")
                    key, text = (s, text) if n == _ENTRY_KEY else (key, s)
            if key == "location":
                location = text
    return location if external else None


def _walk(buf, start: int, end: int, kind: str, out: list, depth: int = 0) -> None:
    """Append to ``out`` the external data locations of the tensors in the message of
    type ``kind`` in buf[start:end]."""
    if depth > _MAX_DEPTH:
        raise _NotProtobuf("nested too deep")
    children = _CHILDREN[kind]
    for number, wire, value in _fields(buf, start, end):
        child = children.get(number)
        if child is None or wire != 2:
            continue
        if child == "tensor":
            location = _tensor_location(buf, *value)
            if location is not None:
                out.append(location)
        else:
            _walk(buf, *value, child, out, depth + 1)


def _locations(buf, size: int) -> list[str]:
    out: list[str] = []
    _walk(buf, 0, size, "model", out)
    return sorted(set(out))


def external_data_locations(path) -> list[str]:
    """The external data files (locations, relative to the model's folder) that the
    tensors of the ONNX model ``path`` name, sorted, each once; [] for a model stored
    in one file, or a file that is not an ONNX protobuf (its loader says why).

    Raises OSError when the file cannot be read."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return []
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            try:
                return _locations(buf, size)
            except _NotProtobuf:
                return []


def model_sha256(path) -> str | None:
    """The sha256 (hex) of the reconstructor file ``path``: of its bytes, as
    :func:`models.metadata.file_sha256`, for a linear model or an ONNX model stored in
    one file; for an ONNX model with external data, of the ``.onnx``'s digest and each
    external data file's name and digest, so a change to any of them changes it. None
    when ``path`` cannot be read (its loader says why).

    Raises
    ------
    ModelError
        An external data file that the model names is missing or cannot be read
        (naming it): onnxruntime could not load the model either.
    """
    path = os.fspath(path)
    if not path.endswith(".onnx"):
        return file_sha256(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                return hashlib.sha256(b"").hexdigest()
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                digest = hashlib.sha256(buf).hexdigest()
                try:
                    locations = _locations(buf, size)
                except _NotProtobuf:
                    locations = []
    except (OSError, ValueError):
        return None
    if not locations:
        return digest
    folder = os.path.dirname(os.path.abspath(path))
    h = hashlib.sha256(b"rtcd model files 1\0" + digest.encode("ascii"))
    for location in locations:
        full = os.path.join(folder, location)
        sha = file_sha256(full) if os.path.isfile(full) else None
        if sha is None:
            raise ModelError(f"{path}: its external data file {location!r} ({full}) is "
                             f"{'missing' if not os.path.exists(full) else 'not readable'}; "
                             "the model's tensors are stored there")
        h.update(f"\0{location}\0{sha}".encode("utf-8", "surrogateescape"))
    return h.hexdigest()
