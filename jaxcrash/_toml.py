"""Reading and checking the TOML configs of every study (one `ConfigError` line per problem).

`load_toml` reads a file; `number`, `whole` and `table` check one key's value and name the key,
the value and what is allowed when it is wrong. The schemas themselves are written once, in
the study's page under `docs/`.
"""

from __future__ import annotations

import math
import sys

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """An invalid configuration (the message names the key and what is allowed)."""


def load_toml(path) -> dict:
    """The TOML file's contents. A file that is missing, a folder, unreadable, not UTF-8 text
    or not valid TOML is one `ConfigError` line naming the file."""
    name = repr(str(path))
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"config file {name} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {name} is a folder: give a TOML file") from None
    except PermissionError:
        raise ConfigError(f"config file {name} cannot be read: permission denied") from None
    except UnicodeDecodeError as error:
        raise ConfigError(
            f"config file {name} is not a TOML text file (not UTF-8 at byte {error.start})"
        ) from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"config file {name} is not valid TOML: {error}") from None
    except OSError as error:
        raise ConfigError(f"config file {name} cannot be read: {error.strerror}") from None


def number(key: str, value, *, minimum: float | None = None, strict: bool = False) -> float:
    """`value` as a float: a finite TOML int or float (not a boolean), at least `minimum`
    (above it where `strict`); else one `ConfigError` line naming `key`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{key} {value!r} is invalid: must be a finite number")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ConfigError(
            f"{key} {value!r} is invalid: must be {'>' if strict else '>='} {minimum:g}"
        )
    return float(value)


def table(key: str, value, allowed=None) -> dict:
    """`value` checked to be a TOML table whose keys are among `allowed` (any keys where
    `allowed` is None); else one `ConfigError` line naming `key`."""
    if not isinstance(value, dict):
        if allowed is None:
            raise ConfigError(f"{key} must be a table")
        raise ConfigError(f"{key} must be a table with keys {', '.join(allowed)}")
    if allowed is not None:
        unknown = sorted(set(value) - set(allowed))
        if unknown:
            raise ConfigError(
                f"{key}: unknown key(s) {unknown}: allowed are {', '.join(allowed)}"
            )
    return value
