"""The range a setting may take, declared beside its default: ``field(default=..., metadata=within(lo, hi))``.

Every section of the harness's settings (``bench.harness.settings``) is a dataclass whose fields carry
their type (the annotation) and, here, their range; ``Settings.with_overrides`` checks both for every
value a user gives (``--set``, a sweep grid, a received manifest), once, before anything runs, with
the code the workers use.  A value outside its range is refused in one line naming the key; inside
it, the run is meant to work (ranges also keep values that pass a sign test but crash or exhaust the
machine later: a time limit of 1e10 s overflows a timer, 10^7 collocation intervals allocate until
the machine has no memory left)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False  # low itself excluded
    why: str = ""  # what the bounds protect, for the message

    def check(self, key: str, value) -> None:
        """A ValueError naming ``key`` where a number lies outside the range (None passes: "not set")."""
        if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            return
        above = value > self.low if self.low_open else value >= self.low
        if above and value <= self.high:
            return
        raise ValueError(f"setting '{key}' = {value!r}: must be {self.describe()}"
                         + (f" ({self.why})" if self.why else ""))

    def describe(self) -> str:
        parts = []
        if self.low > -math.inf:
            parts.append(f"{'>' if self.low_open else '>='} {self.low:g}")
        if self.high < math.inf:
            parts.append(f"<= {self.high:g}")
        return " and ".join(parts) or "any number"


def within(low: float = -math.inf, high: float = math.inf, low_open: bool = False, why: str = "") -> dict:
    """A dataclass field's metadata declaring its range."""
    return {"range": Range(float(low), float(high), low_open, why)}


def range_of(f) -> Range | None:
    """The range a dataclass field declares, or None."""
    return f.metadata.get("range") if f.metadata else None
