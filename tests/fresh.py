"""``fresh(x)``: an object's attributes read past mypy's narrowing (the tests are type-checked).

mypy narrows an attribute or property on an ``assert`` (``assert not store.moving_expected``
makes it ``Literal[False]``) and keeps it narrowed across the calls that change it, so a later
``assert store.moving_expected`` looks always false to it, and the rest of the test
unreachable (python/mypy#11969). ``fresh(x)`` is ``x`` itself, through a call: an attribute
read from it is not narrowed. Write the assert that a later one contradicts as
``assert not fresh(store).moving_expected``: the test is the same, and all of it is checked.
"""

from __future__ import annotations

from typing import TypeVar

__all__ = ["fresh"]

T = TypeVar("T")


def fresh(obj: T) -> T:
    """``obj``, unchanged (see the module's docstring)."""
    return obj
