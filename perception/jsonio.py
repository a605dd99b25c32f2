"""Reading JSON files with errors that name the file and what it was meant to hold."""

from __future__ import annotations

import json
from pathlib import Path


def load_json(path, what: str, missing_hint: str = ""):
    """Parse a JSON file; a missing or malformed file raises an error naming ``what`` and the path.

    Examples
    --------
    >>> load_json("/nonexistent.json", "pose file")
    Traceback (most recent call last):
    ...
    FileNotFoundError: pose file not found: /nonexistent.json
    """
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{what} not found: {path}{missing_hint}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{what} {path}: not valid JSON ({e})") from None
