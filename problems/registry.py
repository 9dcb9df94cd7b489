"""Named problems: a model and a desired motion (``salute``, ``salute_loaded``, ...)."""

from __future__ import annotations

from dataclasses import dataclass

from problems.equations import ArmModel, load_model
from problems.motions import MOTIONS, Motion


class UnknownProblemError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


@dataclass(frozen=True)
class Problem:
    name: str
    model: ArmModel
    motion: Motion

    @property
    def description(self) -> str:
        return self.motion.description


def problem_names() -> tuple[str, ...]:
    return tuple(MOTIONS)


def get_problem(name: str, dt_s: float | None = None) -> Problem:
    """The named problem on the built-in arm model; unknown names list the valid ones."""
    if name not in MOTIONS:
        raise UnknownProblemError(f"unknown problem '{name}' (valid: {', '.join(MOTIONS)})")
    motion = MOTIONS[name]() if dt_s is None else MOTIONS[name](dt_s=dt_s)
    return Problem(name, load_model(), motion)
