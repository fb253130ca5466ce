"""Reading TOML files with errors an operator can act on."""
from __future__ import annotations

import tomllib
from pathlib import Path

from .errors import InputError


def load_toml(path: str | Path, what: str) -> dict:
    """The parsed document of a TOML file.

    Raises
    ------
    InputError
        ``"<what> <path> does not exist"`` or ``"<path>: not valid TOML: ..."``.
    """
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{what} {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid TOML: {e}") from None
