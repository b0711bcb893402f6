"""Names that become path components (culture, target, preset and recording names).

A name from a config, a preset file or a dataset ends up in a file name (``OUT/.../NAME.json``,
a cache folder, a vehicle key ``recording/track``), so it must be a plain slug: one to 64
letters, digits, ``.``, ``_``, ``-`` or ``~`` (the simulator's rollout suffix ``rec~r3``),
starting with a letter or digit. That rules out ``..``,
``/``, ``\\``, absolute paths, spaces and empty names. Every such name passes ``check_name``
once, where it enters the program.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import TypeGuard

from dlirl.errors import ConfigError, short_repr

#: A safe name: a letter or digit, then up to 63 letters, digits, '.', '_', '-' or '~'.
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._~-]{0,63}")
RULE = "1-64 letters, digits, '.', '_', '-' or '~', starting with a letter or digit"


def is_safe_name(value: object) -> TypeGuard[str]:
    """Whether ``value`` is a string that is safe as one path component (see NAME_PATTERN)."""
    return isinstance(value, str) and NAME_PATTERN.fullmatch(value) is not None


def check_name(value: object, what: str,
               error: Callable[[str], Exception] = ConfigError) -> str:
    """``value`` if it is a safe name, else ``error(message)`` raised (default ConfigError): one
    line saying ``what`` it is (``target name``, ``recording id``), the value and the rule. The
    caller puts the file or key in front (``error`` may be a DataFormatError factory)."""
    if not is_safe_name(value):
        raise error(f"{what} {short_repr(value, 80)} is not a safe name ({RULE})")
    return value
