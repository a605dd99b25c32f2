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


def write_json(path, obj, indent: int = 1) -> Path:
    """Write ``obj`` as JSON to ``path`` (parent folders made), print where, return the path.

    What every ``--json OUT`` option of the command line does.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=indent))
    print(f"wrote {path}")
    return path
