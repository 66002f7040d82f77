"""Field checks shared by every config's `validate()`: ValueError naming the first bad field."""

from __future__ import annotations

import dataclasses
import math


def check_fields(config, counts=(), positive=(), unit=(), rates=(), nonnegative=()) -> None:
    """Every float field finite (`inf` passes `> 0` and then diverges: refused here); counts:
    integers >= 1; positive: > 0; unit: in [0, 1]; rates: in (0, 1]; nonnegative: >= 0."""
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{field.name}={value} must be a finite number")
    for name in counts:
        if getattr(config, name) < 1:
            raise ValueError(f"{name}={getattr(config, name)} must be at least 1")
    for name in positive:
        if not getattr(config, name) > 0:
            raise ValueError(f"{name}={getattr(config, name)} must be positive")
    for name in unit:
        if not 0 <= getattr(config, name) <= 1:
            raise ValueError(f"{name}={getattr(config, name)} must lie in [0, 1]")
    for name in rates:
        if not 0 < getattr(config, name) <= 1:
            raise ValueError(f"{name}={getattr(config, name)} must lie in (0, 1]")
    for name in nonnegative:
        if not getattr(config, name) >= 0:
            raise ValueError(f"{name}={getattr(config, name)} must be >= 0")
