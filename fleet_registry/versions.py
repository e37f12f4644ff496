"""A library by its version as callers give it, the whole content hash or a unique prefix of it: the
lookup that the library and the active-library methods share."""

from __future__ import annotations

import re

from sqlalchemy import select
from sqlalchemy.orm import Session

from fleet_registry import models as m
from fleet_registry.errors import Conflict, NotFound
from fleet_registry.inputs import storable

_HEX = re.compile(r"^[0-9a-f]+$")
_MIN_PREFIX = 8  # hex characters that may stand for a library version


def library_row(session: Session, version: str) -> m.Library:
    row = session.get(m.Library, storable("version", version))
    if row is not None:
        return row
    if _MIN_PREFIX <= len(version) < m.SHA256_LEN and _HEX.match(version):
        query = select(m.Library).where(m.Library.version.startswith(version)).limit(2)
        rows = session.scalars(query).all()
        if len(rows) == 1:
            return rows[0]
        if rows:
            raise Conflict(f"library version prefix {version!r} is ambiguous: give more characters")
    raise NotFound("library", version)
