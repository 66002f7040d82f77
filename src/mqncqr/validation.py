"""Field checks shared by every config's `validate()`: ValueError naming the first bad field."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping


class FieldError(ValueError):
    """A config field's value refused: `"<field>=<value> <why>"`, so that the command line,
    which knows the flag that set the field, can name the flag instead (:meth:`for_flags`)."""

    def __init__(self, field: str, value, why: str):
        self.field, self.value, self.why = field, value, why
        self.shown = repr(value) if isinstance(value, str) else str(value)
        super().__init__(f"{field}={self.shown} {why}")

    def for_flags(self, flags: Mapping[str, str]) -> str:
        """The message with the fields named by their flags (`flags`: field -> flag): the bad
        field, and the snake_case fields its reason names; fields without a flag keep their
        names."""
        why = re.sub(r"\b[a-z][a-z0-9]*(?:_[a-z0-9]+)+\b",
                     lambda match: flags.get(match.group(0), match.group(0)), self.why)
        flag = flags.get(self.field)
        return f"{flag} {self.shown} {why}" if flag else f"{self.field}={self.shown} {why}"


def cli_flags(config) -> dict[str, str]:
    """field -> flag for a config whose fields are flags of their own names (tyro's
    `--field-name`, as `mqncqr train` parses them)."""
    return {f.name: "--" + f.name.replace("_", "-") for f in dataclasses.fields(config)}


def check_fields(config, counts=(), positive=(), unit=(), rates=(), nonnegative=()) -> None:
    """Every float field finite (`inf` passes `> 0` and then diverges: refused here); counts:
    integers >= 1; positive: > 0; unit: in [0, 1]; rates: in (0, 1]; nonnegative: >= 0."""
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise FieldError(field.name, value, "must be a finite number")
    for names, refused, why in ((counts, lambda v: v < 1, "must be at least 1"),
                                (positive, lambda v: not v > 0, "must be positive"),
                                (unit, lambda v: not 0 <= v <= 1, "must lie in [0, 1]"),
                                (rates, lambda v: not 0 < v <= 1, "must lie in (0, 1]"),
                                (nonnegative, lambda v: not v >= 0, "must be >= 0")):
        for name in names:
            if refused(getattr(config, name)):
                raise FieldError(name, getattr(config, name), why)
