"""Configuration as validated data: the one mechanism behind the experiment config
(``dlirl.experiments.config``) and the SUMO culture presets (``dlirl.synth.preset``).

A TOML table is a pydantic model derived from ``Table``: unknown keys are errors naming the
closest known key, types are strict (``"false"`` is not a bool, ``1.5`` is not an integer; only
an integer may stand for a float), numbers are finite, a missing required key says what it is
for (its field ``description``). ``validate`` turns the first error into one ConfigError line
``key.path: message`` (``schemes.cross_cultural[1]: fraction 1.5 is outside (0, 1]``), never
a pydantic dump. New keys are added as fields of these models, nowhere else.
"""

from __future__ import annotations

import difflib
import re
from typing import Any, ClassVar, TypeVar

from pydantic import AliasChoices, BaseModel, ConfigDict, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from dlirl.errors import ConfigError

T = TypeVar("T", bound=BaseModel)


def key_error(key: str, message: str) -> PydanticCustomError:
    """An error about ``key`` of the table being validated (its key path gets ``.key``); raise
    it from a validator of that table."""
    return PydanticCustomError("key_error", "{message}", {"key": key, "message": message})


def unique(values: tuple[Any, ...]) -> tuple[Any, ...]:
    """``values`` if no value repeats (an ``AfterValidator`` of list fields)."""
    seen: set[Any] = set()
    for v in values:
        if v in seen:
            raise ValueError(f"{v!r} is given twice")
        seen.add(v)
    return values


class Table(BaseModel):
    """A TOML table: unknown keys, wrong types and non-finite numbers are errors; immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    #: fields set by the program, not keys of the file
    internal_keys: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    def keys(cls) -> list[str]:
        """The keys this table accepts in a file."""
        out: list[str] = []
        for name, f in cls.model_fields.items():
            if name in cls.internal_keys:
                continue
            if isinstance(f.validation_alias, AliasChoices):
                out += [c for c in f.validation_alias.choices if isinstance(c, str)]
            else:
                out.append(f.alias or name)
        return out

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data  # pydantic reports "must be a table"
        known = cls.keys()
        for key in data:
            if key not in known:
                close = difflib.get_close_matches(str(key), known, n=1)
                hint = f"did you mean {close[0]!r}?" if close else f"known: {', '.join(known)}"
                raise key_error(str(key), f"unknown key ({hint})")
        for name, f in cls.model_fields.items():
            key = f.alias or name
            if f.is_required() and key not in data and not (
                    isinstance(f.validation_alias, AliasChoices)
                    and any(c in data for c in f.validation_alias.choices)):
                raise key_error(key, f"missing ({f.description})" if f.description else "missing")
        return data


#: One message per pydantic error type a file can meet.
_MESSAGES = {
    "bool_type": "must be true or false",
    "int_type": "must be an integer",
    "int_from_float": "must be an integer",
    "float_type": "must be a number",
    "string_type": "must be a string",
    "tuple_type": "must be a list",
    "list_type": "must be a list",
    "model_type": "must be a table",
    "model_attributes_type": "must be a table",
    "dict_type": "must be a table",
    "finite_number": "must be a finite number",
}


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_.*+-]+")


def key_path(loc: tuple[int | str, ...]) -> str:
    """``("schemes", "cross_cultural", 1)`` -> ``schemes.cross_cultural[1]``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part != "[key]":  # pydantic's marker of a bad dict key: the key itself says it
            text = part if _PLAIN_KEY.fullmatch(part) else repr(part)
            out += f".{text}" if out else text
    return out or "file"


def one_line(exc: ValidationError) -> str:
    """The first error of ``exc`` as ``key.path: message``."""
    err = exc.errors(include_url=False)[0]
    loc, kind, ctx = tuple(err["loc"]), err["type"], err.get("ctx") or {}
    if "key" in ctx:
        loc, message = (*loc, ctx["key"]), str(ctx["message"])
    elif kind == "value_error":
        message = str(ctx.get("error", err["msg"]))
    elif kind == "too_short":
        message = f"must not be empty, got {_show(err['input'])}"
    elif kind in _MESSAGES:
        message = f"{_MESSAGES[kind]}, got {_show(err['input'])}"
    else:
        message = f"{err['msg'].replace('Input should be', 'must be')}, got {_show(err['input'])}"
    return " ".join(f"{key_path(loc)}: {message}".split())


def validate(model: type[T], doc: Any, *, where: str | None = None,
             context: dict[str, Any] | None = None) -> T:
    """``doc`` (a parsed TOML document) validated into ``model``; else one ConfigError line,
    prefixed with ``where`` (the file) when given."""
    try:
        return model.model_validate(doc, context=context)
    except ValidationError as exc:
        message = one_line(exc)
        raise ConfigError(f"{where}: {message}" if where else message) from None
