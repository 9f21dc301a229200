"""Valid ranges of numeric settings, declared beside the field they bound.

A config dataclass declares a numeric field with :func:`ranged` (a ``dataclasses.field``
whose ``metadata["range"]`` is a :class:`Range`) and calls :func:`check_ranges` in its
``__post_init__``. A recipe is checked the same way when it loads, on the composed config,
so that the message names the recipe's key (``rl.gamma``, ``stage.imitation.lr``): the
recipe's schemas are derived from the same dataclasses and keep the fields' metadata.
There is no other list of ranges.

A value out of range is a :class:`RangeError`, one line naming the key, the value and the
range.

Examples:
    >>> import dataclasses
    >>> @dataclasses.dataclass
    ... class Discount:
    ...     gamma: float = ranged(0.9, ge=0, lt=1, what="the discount")
    ...     def __post_init__(self):
    ...         check_ranges(self)
    >>> Discount(gamma=1.5)
    Traceback (most recent call last):
    ...
    steer_torchrl.ranges.RangeError: gamma=1.5 is out of range: the discount must be in [0, 1)
    >>> check_ranges(Discount(), prefix="rl.")  # in range: nothing to say
    >>> str(Range(gt=0)), str(Range(ge=-1, le=1, also=(None, -math.inf, math.inf)))
    ('> 0', 'in [-1, 1] or -inf or inf')
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

from steer_torchrl.errors import UserError

__all__ = ["INFINITIES", "RANGE", "Range", "RangeError", "check_ranges", "range_of", "ranged",
           "ranged_as"]  # fmt: skip

#: The metadata key of a field's :class:`Range`.
RANGE = "range"


class RangeError(UserError, ValueError):
    """A numeric setting outside its declared range."""


def _num(x: float) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclasses.dataclass(frozen=True)
class Range:
    """An interval, bounds open (``gt``, ``lt``) or closed (``ge``, ``le``) or absent, and
    values allowed besides it (``also``: e.g. ``None``, or ``-inf`` and ``inf``)."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    also: tuple[Any, ...] = ()
    what: str = ""

    def __contains__(self, value: Any) -> bool:
        if any(value is a or (a is not None and value == a) for a in self.also):
            return True
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return False
        # Written as "not below / not above" so that NaN is out of every range.
        return not (
            (self.ge is not None and not value >= self.ge)
            or (self.gt is not None and not value > self.gt)
            or (self.le is not None and not value <= self.le)
            or (self.lt is not None and not value < self.lt)
        )

    def __str__(self) -> str:
        """What the message says after "must be": ``> 0``, ``>= 1`` where one side is open
        to infinity, else ``in [0, 1)``; then the values allowed besides (``or -inf or inf``)."""
        lower = (">=", self.ge) if self.ge is not None else (">", self.gt)
        upper = ("<=", self.le) if self.le is not None else ("<", self.lt)
        if lower[1] is not None and upper[1] is not None:
            lo = f"[{_num(self.ge)}" if self.ge is not None else f"({_num(self.gt)}"
            hi = f"{_num(self.le)}]" if self.le is not None else f"{_num(self.lt)})"
            span = f"in {lo}, {hi}"
        elif lower[1] is not None:
            span = f"{lower[0]} {_num(lower[1])}"
        elif upper[1] is not None:
            span = f"{upper[0]} {_num(upper[1])}"
        else:
            span = "a number"
        extra = [_num(a) for a in self.also if a is not None]
        return " or ".join([span, *extra])


def ranged(
    default: Any = dataclasses.MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    also: tuple[Any, ...] = (),
    what: str = "",
    **field_kwargs: Any,
) -> Any:
    """A dataclass field with its valid range: ``dataclasses.field(default=...)`` plus
    ``metadata={"range": Range(...)}``. ``also``: values allowed outside the interval
    (``None`` for an optional setting; ``-math.inf, math.inf`` for a threshold that can
    turn a rule off). ``what``: a few words naming the setting, for the message."""
    return dataclasses.field(
        default=default,
        metadata={RANGE: Range(ge, gt, le, lt, tuple(also), what)},
        **field_kwargs,
    )


def range_of(cls: type, name: str) -> Range | None:
    """The declared :class:`Range` of dataclass ``cls``'s field ``name`` (None: unranged)."""
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    return field.metadata.get(RANGE)


def ranged_as(cls: type, name: str, default: Any) -> Any:
    """A field with dataclass ``cls``'s field ``name``'s range and another default: a recipe
    schema's copy of a stage's setting, declared once, in the stage's config."""
    return dataclasses.field(default=default, metadata={RANGE: range_of(cls, name)})


def check_ranges(config: Any, prefix: str = "") -> None:
    """Raise :class:`RangeError` for the first field of ``config`` out of its range.

    ``config``: a dataclass instance, or an OmegaConf node of a structured config (what
    :func:`steer_torchrl.pipeline.load_recipe` composes); nested configs are checked too, their
    keys written ``prefix + "section.field"``.
    """
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        cls: Any = type(config)
        values = vars(config)
    else:
        from omegaconf import DictConfig, OmegaConf

        if not isinstance(config, DictConfig):
            return
        cls = OmegaConf.get_type(config)
        if not dataclasses.is_dataclass(cls):
            return  # a free-form mapping (e.g. collector.ray_init)
        values = config  # by item: an attribute may be a method's name (``env.game.keys``)
    for field in dataclasses.fields(cls):
        if field.name not in values:  # a node without the field: nothing to check
            continue
        value = values[field.name]
        span = field.metadata.get(RANGE)
        if span is not None and value not in span:
            what = f"{span.what} " if span.what else ""
            shown = value if isinstance(value, numbers.Real | type(None)) else repr(value)
            raise RangeError(f"{prefix}{field.name}={shown} is out of range: {what}must be {span}")
        check_ranges(value, f"{prefix}{field.name}.")


#: ``also`` of a threshold that ``-inf`` turns off and ``inf`` makes always fire.
INFINITIES = (-math.inf, math.inf)
