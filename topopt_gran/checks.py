"""Checked arguments: a value of the right type inside its range, or one message saying so.

:class:`Param` states what a value means and which values it takes (range,
unit, choices, an "automatic" value); :func:`check_arg` refuses anything else
with one message naming the argument, the value and the accepted range. Used
for problem parameters (``topopt_gran.model.parameters``), CLI flags and API
arguments, and optimiser options (``topopt_gran.optim.options``), so that
every bad input reads the same way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from topopt_gran.errors import InputError

_NO_AUTO = object()


@dataclass(frozen=True)
class Param:
    """What a problem parameter means and which values it takes.

    ``low``/``high``: bounds of a number (``None``: unbounded), excluded when
    ``low_open``/``high_open``. ``choices``: the accepted strings. ``auto``: a
    value outside the range that means "chosen by the problem" (e.g.
    ``t_end = 0``: long enough for the pulse), stated in ``doc``.
    """

    doc: str
    unit: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple | None = None
    auto: object = _NO_AUTO

    def range_text(self) -> str:
        """``(0, 1000] m/s``, ``one of newmark, verlet, rk4``, ``0 (auto) or [0.001, 1]``."""
        if self.choices is not None:
            return "one of " + ", ".join(map(str, self.choices))
        if self.low is None and self.high is None:
            text = "any finite value"
        else:
            lo = "-inf" if self.low is None else _num(self.low)
            hi = "inf" if self.high is None else _num(self.high)
            text = f"{'(' if self.low_open or self.low is None else '['}{lo}, {hi}" \
                   f"{')' if self.high_open or self.high is None else ']'}"
        if self.unit:
            text += f" {self.unit}"
        if self.auto is not _NO_AUTO:
            text = f"{self.auto!r} (automatic) or {text}"
        return text

    def accepts(self, value) -> bool:
        """``value`` (already of the parameter's type) lies in the range or choices."""
        if self.auto is not _NO_AUTO and value == self.auto:
            return True
        if self.choices is not None:
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return True  # strings and flags without choices: any value
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        return not (self.high is not None and (value > self.high or (self.high_open and value == self.high)))


def _num(v) -> str:
    """``1000000`` for an int bound, ``0.001``/``1e-06`` for a float one."""
    return str(v) if isinstance(v, int) else f"{v:.6g}"


def _is_kind(value, kind: type) -> bool:
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    return isinstance(value, kind)


def accepted_text(kind: type, spec: Param | None) -> str:
    """``int in [2, 1000000] beads``, ``one of newmark, verlet, rk4``, ``bool``."""
    if spec is not None and spec.choices is not None:
        return spec.range_text()
    if spec is not None and kind in (int, float):
        return f"{kind.__name__} in {spec.range_text()}"
    return kind.__name__


def check_arg(label: str, value, kind: type, spec: Param | None = None, sep: str = "=", default=_NO_AUTO,
              name: str | None = None):
    """Refuse ``value`` of argument ``label`` unless it is a ``kind`` inside ``spec``; return it.

    The one message format for problem parameters (``--set n=1``), CLI flags
    (``--vtk-every 0``, ``sep=" "``) and API arguments (``max_iter=-1``): the
    argument, the value, the accepted type and range, what it means.
    """
    shown = f"{label}{sep}{value!r}"
    accepted = accepted_text(kind, spec)
    tail = "" if default is _NO_AUTO else f"; default {default!r}"
    ok_auto = spec is not None and spec.auto is not _NO_AUTO and value == spec.auto
    if not (_is_kind(value, kind) or ok_auto):
        what = "a finite number" if kind is float else f"a value of type {kind.__name__}"
        raise InputError(f"{shown}: expected {what} ({accepted}{tail})")
    if spec is not None and not spec.accepts(value):
        raise InputError(f"{shown} is out of range: {name or label.lstrip('-')} takes {accepted} "
                         f"({spec.doc}{tail})")
    return value


