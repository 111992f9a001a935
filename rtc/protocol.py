"""The versioned JSON messages of the command channel.

Request:  ``{"v": 1, "id": str, "cmd": str, "args": {...}}``
Reply:    ``{"v": 1, "id": str, "ok": true, "result": {...}}`` or
          ``{"v": 1, "id": str, "ok": false, "error": {"code": str, "message": str}}``
Event (published): ``{"v": 1, "event": str, "time": float, ...}``

Error codes: ``bad_request`` (malformed or unknown command), ``bad_value``
(a refused argument), ``not_ready`` (the process concerned is not running),
``failed`` (the command was valid but could not be carried out), ``timeout``.
"""

from __future__ import annotations

import json
import uuid

VERSION = 1


class ProtocolError(Exception):
    """A message that does not follow the protocol."""


class CommandError(Exception):
    """A command refused or failed; carries the wire error code."""

    def __init__(self, code: str, message: str):
        self.code = code
        super().__init__(message)


def request(cmd: str, **args) -> dict:
    return {"v": VERSION, "id": uuid.uuid4().hex, "cmd": cmd, "args": args}


def encode(msg: dict) -> bytes:
    return json.dumps(msg, separators=(",", ":")).encode()


def decode(data: bytes) -> dict:
    try:
        msg = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ProtocolError(f"not JSON: {exc}") from None
    if not isinstance(msg, dict):
        raise ProtocolError("a message must be a JSON object")
    if msg.get("v") != VERSION:
        raise ProtocolError(f"protocol version {msg.get('v')!r}, this side speaks {VERSION}")
    return msg


def reply_ok(req_id, result=None) -> dict:
    return {"v": VERSION, "id": req_id, "ok": True, "result": result if result is not None else {}}


def reply_error(req_id, code: str, message: str) -> dict:
    return {"v": VERSION, "id": req_id, "ok": False, "error": {"code": code, "message": message}}
