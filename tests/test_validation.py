"""validation.check_fields: every config refuses non-finite numbers, naming the field."""

from __future__ import annotations

import dataclasses
import math

import pytest

from mqncqr.algos import ALGORITHMS
from mqncqr.validation import FieldError, check_fields, cli_flags


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_every_float_field_of_every_config_must_be_finite(name, bad):
    """`inf` passes `> 0` and diverges at the first update: each float field, set to a
    non-finite value alone, is refused by name."""
    config = ALGORITHMS[name].default_config()
    config.validate()
    floats = [f.name for f in dataclasses.fields(config)
              if isinstance(getattr(config, f.name), float)]
    assert floats  # learning rates at least
    for field in floats:
        with pytest.raises(ValueError, match=rf"^{field}=.* must be a finite number"):
            dataclasses.replace(config, **{field: bad}).validate()


def test_the_ranges_and_their_messages():
    @dataclasses.dataclass
    class Config:
        n: int = 1
        lr: float = 1e-3
        gamma: float = 0.99
        tau: float = 5e-3
        weight: float = 0.0
        threshold: float | None = None

    fields = dict(counts=("n",), positive=("lr",), unit=("gamma",), rates=("tau",),
                  nonnegative=("weight",))
    check_fields(Config(), **fields)  # None (an optional field) is left alone
    for change, message in [(dict(n=0), "n=0 must be at least 1"),
                            (dict(lr=0.0), "lr=0.0 must be positive"),
                            (dict(gamma=1.5), r"gamma=1.5 must lie in \[0, 1\]"),
                            (dict(tau=0.0), r"tau=0.0 must lie in \(0, 1\]"),
                            (dict(weight=-5.0), "weight=-5.0 must be >= 0"),
                            (dict(threshold=math.nan), "threshold=nan must be a finite")]:
        with pytest.raises(ValueError, match=message):
            check_fields(Config(**change), **fields)
    for weight in (0.0, 3.0):  # the bounds themselves pass
        check_fields(Config(weight=weight), **fields)


def test_a_refused_field_is_named_by_its_flag_where_the_command_line_has_one():
    @dataclasses.dataclass
    class Config:
        train_steps: int = 10
        start_steps: int = -2
        batch_size: int = 0

    err = FieldError("start_steps", -2, "must lie in [0, train_steps)")
    assert str(err) == "start_steps=-2 must lie in [0, train_steps)"  # the library's message
    assert isinstance(err, ValueError)
    assert err.for_flags(cli_flags(Config())) == "--start-steps -2 must lie in [0, --train-steps)"
    renamed = {"train_steps": "--sac-steps", "start_steps": "--start-steps"}
    assert err.for_flags(renamed) == "--start-steps -2 must lie in [0, --sac-steps)"
    assert err.for_flags({}) == str(err)
    with pytest.raises(FieldError) as caught:  # a field the command has no flag for
        check_fields(Config(start_steps=0), counts=("batch_size",))
    assert caught.value.for_flags(renamed) == "batch_size=0 must be at least 1"
    text = FieldError("anchor", "top", "is not one of ('bottom', 'median')")
    assert text.for_flags(cli_flags(Config())) == str(text)  # no flag: unchanged
    assert (text.for_flags({"anchor": "--anchor"})
            == "--anchor 'top' is not one of ('bottom', 'median')")
