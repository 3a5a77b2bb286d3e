"""Validation shared by the methods' frozen parameter dataclasses."""

from __future__ import annotations

from collections.abc import Iterable


def check_fields(params: object, checks: Iterable[tuple[str, bool, str]]) -> None:
    """Raise ValueError for the first (field, ok, accepted) with ``ok`` false, naming the
    dataclass, the field, the accepted values and the value given."""
    for name, ok, accepted in checks:
        if not ok:
            raise ValueError(f"{type(params).__name__}.{name} must be {accepted}, got {getattr(params, name)!r}")


def shared_checks(params: object) -> list[tuple[str, bool, str]]:
    """The checks of the fields every method's parameters share (``sigma``, ``min_range``,
    ``min_points``, ``free_space_sigmas``: same name, meaning, unit and default), for
    :func:`check_fields`."""
    p = params
    return [
        ("sigma", p.sigma > 0, "> 0 (metres)"),
        ("min_range", p.min_range >= 0, ">= 0 (metres)"),
        ("min_points", isinstance(p.min_points, int) and not isinstance(p.min_points, bool) and p.min_points >= 2,
         "an int >= 2"),
        ("free_space_sigmas", p.free_space_sigmas > 0, "> 0 (sigmas)"),
    ]
