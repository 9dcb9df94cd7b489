"""Named problems: a model and a desired motion (``salute``, ``salute_loaded``, ...), and the
one problem selector the command line shares (``--problem NAME [NAME ...]``)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from problems.equations import ArmModel, load_model
from problems.motions import MOTIONS, Motion


class UnknownProblemError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


@dataclass(frozen=True, eq=False)
class Problem:
    name: str
    model: ArmModel
    motion: Motion

    @property
    def description(self) -> str:
        return self.motion.description

    @cached_property
    def _frames(self):
        from problems.frames import motion_frames

        return motion_frames(self.model, self.motion)

    def frames(self):
        """The frame problems on the desired motion (built once per Problem object)."""
        return self._frames

    @property
    def has_lower_bounds(self) -> bool:
        """Whether any muscle must carry a stress above zero (``lb != 0`` somewhere)."""
        return bool((self.frames().lb != 0).any())


def problem_names() -> tuple[str, ...]:
    return tuple(MOTIONS)


def get_problem(name: str, dt_s: float | None = None) -> Problem:
    """The named problem on the built-in arm model; unknown names list the valid ones."""
    if name not in MOTIONS:
        raise UnknownProblemError(f"unknown problem '{name}' (valid: {', '.join(MOTIONS)})")
    motion = MOTIONS[name]() if dt_s is None else MOTIONS[name](dt_s=dt_s)
    return Problem(name, load_model(), motion)


def select(names: list[str] | None, default: list[str] | None = None) -> list[str]:
    """The problem selector: names checked against the registry (unknown ones named with the
    valid choices); ``None`` means ``default`` (or every problem)."""
    chosen = list(names) if names else list(default or problem_names())
    for name in chosen:
        if name not in MOTIONS:
            raise UnknownProblemError(f"unknown problem '{name}' (valid: {', '.join(MOTIONS)})")
    return chosen


def add_selector(parser, required: bool = False, help_default: str = "every problem") -> None:
    """``--problem NAME [NAME ...]`` (``--problems`` is the same option) on a subcommand."""
    parser.add_argument("--problem", "--problems", dest="problem", nargs="+", metavar="NAME",
                        required=required,
                        help=f"problem(s) by name (see `python -m bench list`; default: {help_default})")
