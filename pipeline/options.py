"""Stage options: one frozen dataclass per stage, each field declared once.

A field carries its default, its bounds and its help text, and everything
else is derived from that one declaration: ``validate()``, the coercion of
command-line text (``nmcompile stage NAME --opt V`` and ``--set
STAGE.OPT=V`` use the same), the click options and the Makefile defaults.

Example::

    @dataclass(frozen=True)
    class StretchOptions(StageOptions):
        stage: ClassVar[str] = "stretch"
        resolution: float = option(11.25, "Degrees of normal change per texel.", gt=0)

    StretchOptions(resolution=0).validate()   # OptionsError: stretch: resolution must be > 0 ...
    StretchOptions.from_text({"resolution": "5.625"})

Kinds are taken from the default: bool, int, float, str (with ``choices``),
and ``length`` (mm, or a multiple of the model's extent like ``"1e-4x"``;
resolved by ``scale.resolve_length``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

from .errors import OptionsError

__all__ = ["option", "StageOptions", "option_fields"]


def option(default, help: str, *, kind: str | None = None, gt=None, ge=None, lt=None, le=None,
           choices: tuple | None = None, flag: str | None = None):
    """A stage option field: default, help, and the bounds validate() checks.

    kind: "bool", "int", "float", "str" or "length" (default: from the default's type).
    gt/ge/lt/le: numeric bounds (le may name another field, as ``"@sae_samples"``).
    flag: the command-line spelling when it is not ``--field-name``.
    """
    if kind is None:
        kind = {bool: "bool", int: "int", float: "float", str: "str"}[type(default)]
    meta = dict(help=help, kind=kind, gt=gt, ge=ge, lt=lt, le=le, choices=choices, flag=flag)
    return dataclasses.field(default=default, metadata={"option": meta})


def option_fields(cls) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if "option" in f.metadata]


def _bound(value, opts) -> Any:
    if isinstance(value, str) and value.startswith("@"):
        return getattr(opts, value[1:])
    return value


@dataclass(frozen=True)
class StageOptions:
    """Base of every stage's options dataclass (see the module docstring)."""

    stage: ClassVar[str] = "stage"

    def __post_init__(self) -> None:
        # every value in its one spelling (text from a command line, numbers from Python)
        for f in option_fields(type(self)):
            object.__setattr__(self, f.name, type(self).coerce(f.name, getattr(self, f.name)))

    def validate(self) -> None:
        """Raise OptionsError (naming the stage and the option) on a bad value."""
        from .scale import parse_length

        for f in option_fields(type(self)):
            m, v, where = f.metadata["option"], getattr(self, f.name), f"{self.stage}: {f.name}"
            kind = m["kind"]
            if kind == "length":
                parse_length(v, self.stage, f.name)
                continue
            if kind == "bool":
                if not isinstance(v, bool):
                    raise OptionsError(f"{where} must be true or false, not {v!r}")
                continue
            if kind == "str":
                if m["choices"] and v not in m["choices"]:
                    raise OptionsError(f"{where} must be one of {', '.join(m['choices'])}, not {v!r}")
                continue
            if kind == "int" and (isinstance(v, bool) or not isinstance(v, int)):
                raise OptionsError(f"{where} must be an integer, not {v!r}")
            if kind == "float" and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise OptionsError(f"{where} must be a finite number, not {v!r}")
            for key, ok, word in (("gt", lambda a, b: a > b, ">"), ("ge", lambda a, b: a >= b, ">="),
                                  ("lt", lambda a, b: a < b, "<"), ("le", lambda a, b: a <= b, "<=")):
                b = _bound(m[key], self)
                if b is not None and not ok(v, b):
                    name = m[key][1:] if isinstance(m[key], str) else b
                    raise OptionsError(f"{where} must be {word} {name}, not {v!r}")

    @classmethod
    def coerce(cls, name: str, text) -> Any:
        """Command-line text -> the field's type (OptionsError naming the stage)."""
        fields = {f.name: f for f in option_fields(cls)}
        if name not in fields:
            raise OptionsError(f"{cls.stage}: no option {name} (it has {', '.join(fields) or 'none'})")
        kind = fields[name].metadata["option"]["kind"]
        if not isinstance(text, str):
            # one spelling per value, so the API and the command line share cache keys
            if kind == "float" and isinstance(text, int) and not isinstance(text, bool):
                return float(text)
            if kind == "length" and isinstance(text, (int, float)) and not isinstance(text, bool):
                return repr(float(text))
            return text
        if kind == "length":
            t = text.strip().lower()
            try:  # an absolute length in mm: its float spelling ("5e-2" and "0.05" are one value)
                return repr(float(t))
            except ValueError:
                return t
        try:
            if kind == "bool":
                t = text.strip().lower()
                if t not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
                    raise ValueError
                return t in ("1", "true", "yes", "on")
            if kind == "int":
                return int(text)
            if kind == "float":
                return float(text)
        except ValueError:
            raise OptionsError(f"{cls.stage}: {name}={text}: not {'a' if kind != 'int' else 'an'} "
                               f"{'integer' if kind == 'int' else 'number' if kind == 'float' else 'boolean'}") from None
        return text

    @classmethod
    def from_text(cls, values: dict) -> "StageOptions":
        """Options from {field: text or value}; missing fields keep their defaults."""
        return cls(**{k: cls.coerce(k, v) for k, v in values.items()})

    def replace(self, **values) -> "StageOptions":
        return dataclasses.replace(self, **{k: type(self).coerce(k, v) for k, v in values.items()})

    def as_dict(self) -> dict:
        """The options as recorded in artifacts (`params`) and in cache keys."""
        return {f.name: getattr(self, f.name) for f in sorted(dataclasses.fields(self), key=lambda f: f.name)}
