"""Checks on what callers hand the registry: text that every backend can store and compare, names, and
a listing's page."""

from __future__ import annotations

from fleet_registry import models as m
from fleet_registry.errors import InvalidInput

# The largest offset of a listing: far more rows than a registry holds, and inside the 64-bit integer
# that SQLite and PostgreSQL bind (a larger one overflowed there).
MAX_OFFSET = 2**31 - 1


def storable(field: str, value: str, max_len: int | None = None) -> str:
    """``value`` if every backend can store it in a column of ``max_len`` characters and compare it:
    PostgreSQL refuses any text holding a NUL and any longer than its column, SQLite neither."""
    if "\x00" in value:
        raise InvalidInput(field, "must not contain NUL characters")
    if max_len is not None and len(value) > max_len:
        raise InvalidInput(field, f"must be at most {max_len} characters, got {len(value)}")
    return value


def text_field(field: str, value: str) -> str:
    value = value.strip()
    if not value or len(value) > m.NAME_LEN:
        raise InvalidInput(field, f"must be 1 to {m.NAME_LEN} characters, got {len(value)}")
    return storable(field, value)


def check_page(limit: int, offset: int) -> None:
    if not 1 <= limit <= 1000:
        raise InvalidInput("limit", f"{limit} must be in [1, 1000]")
    if not 0 <= offset <= MAX_OFFSET:
        raise InvalidInput("offset", f"{offset} must be in [0, {MAX_OFFSET}]")
