"""The companion's exceptions: few, flat, and carrying what went wrong as attributes."""

from __future__ import annotations

__all__ = ["CompanionError", "ConfigError", "PlannerError"]


class CompanionError(Exception):
    """Base of every error the companion raises on purpose."""


class ConfigError(CompanionError):
    """A configuration or scenario file is missing, unreadable or breaks a rule.

    ``source`` is the file (or other origin) and ``problems`` lists one line per broken rule,
    each naming the field, the value and the rule.
    """

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = problems
        joined = "\n  ".join(problems)
        super().__init__(f"{source}: invalid configuration:\n  {joined}")


class PlannerError(CompanionError):
    """The planner was misused (a bug in the caller, never bad outside input)."""
