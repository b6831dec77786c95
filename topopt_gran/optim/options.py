"""Optimiser options: type and range of each, checked when the optimiser is made.

Each adapter declares ``option_specs = {name: Option(kind, Param(...))}`` next
to its ``Options`` dataclass; :meth:`Optimizer.__init__` calls
:func:`check_options`, so a wrong type or a value out of range is refused
before the problem is evaluated, with one message naming the optimiser, the
option, the value and the accepted range (the same from the CLI's
``--option key=value`` and from ``get_optimizer(name, key=value)``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from topopt_gran.errors import InputError
from topopt_gran.checks import Param, check_arg


@dataclass(frozen=True)
class Option:
    """``kind``: int, float, bool, str or dict. ``spec``: meaning and range (``Param``).
    ``optional``: ``None`` is accepted (and means what ``spec.doc`` says)."""

    kind: type
    spec: Param
    optional: bool = False


def check_option(optimizer: str, name: str, value: Any, option: Option) -> None:
    """Refuse one option value; the message names the optimiser, the option and the accepted range."""
    if value is None and option.optional:
        return
    label = f"{optimizer} option {name}"
    if option.kind is dict:
        if not isinstance(value, Mapping):
            raise InputError(f"{label}={value!r}: expected a mapping of option names to values, e.g. "
                             f"{{\"mu_strategy\": \"adaptive\"}} ({option.spec.doc})")
        return
    check_arg(label, value, option.kind, option.spec, name=name)


def check_options(optimizer: str, options: Any, specs: Mapping[str, Option]) -> None:
    """Check every field of an ``Options`` dataclass against ``specs``."""
    for f in dataclasses.fields(options):
        if f.name in specs:
            check_option(optimizer, f.name, getattr(options, f.name), specs[f.name])
