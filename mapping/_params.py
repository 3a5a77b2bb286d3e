"""Validation shared by the methods' frozen parameter dataclasses."""

from __future__ import annotations

from collections.abc import Iterable


def check_fields(params: object, checks: Iterable[tuple[str, bool, str]]) -> None:
    """Raise ValueError for the first (field, ok, accepted) with ``ok`` false, naming the
    dataclass, the field, the accepted values and the value given."""
    for name, ok, accepted in checks:
        if not ok:
            raise ValueError(f"{type(params).__name__}.{name} must be {accepted}, got {getattr(params, name)!r}")
