"""Ids of rigs, nodes, cameras and shots: safe as a Zenoh key chunk and as a file name."""

import re

from protocol.constants import MAX_ID_LEN
from protocol.errors import ProtocolError

ID_RE = re.compile(r"[A-Za-z0-9_-]{1,%d}" % MAX_ID_LEN)


def check_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it matches ``[A-Za-z0-9_-]{1,64}``, else raise ProtocolError naming it."""
    if not isinstance(value, str) or not ID_RE.fullmatch(value):
        raise ProtocolError(
            f"invalid {what} {value!r}: ids are 1-64 characters of letters, digits, '_' and '-' "
            "(no '/', '.', spaces or '..')"
        )
    return value


def sanitize_id(value: str, fallback: str = "node") -> str:
    """Turn a free-form name (a host name, a file stem) into a valid id."""
    cleaned = re.sub(r"[^A-Za-z0-9_-]", "-", value)[:MAX_ID_LEN].strip("-")
    return cleaned or fallback
