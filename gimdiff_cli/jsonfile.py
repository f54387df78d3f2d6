"""Reading the JSON files of bundles and configs, with errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

from gimdiff_cli.errors import InputError


def read_json_object(path: Path, missing: str = "missing") -> dict:
    """The JSON object in `path`, or InputError: `{path}: {missing}`, not valid JSON, not an object."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: {missing}")
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(value, dict):
        raise InputError(f"{path}: want a JSON object, found a {type(value).__name__}")
    return value


def json_object_line(line: str, where: str) -> dict:
    """One JSONL line -> its JSON object, or InputError `{where}: not valid JSON (...)` / `{where}:
    want a JSON object, found a ...` (`where` names the file and line)."""
    try:
        value = json.loads(line)
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: not valid JSON ({e.msg})") from None
    if not isinstance(value, dict):
        raise InputError(f"{where}: want a JSON object, found a {type(value).__name__}")
    return value


def last_rows(path: Path, key: str) -> dict[str, dict]:
    """A JSONL manifest -> the last row for each value of `key`; lines that are not such rows (a
    foreign file, a torn copy, a row without `key`) are passed over. {} when there is no file."""
    rows: dict[str, dict] = {}
    if Path(path).is_file():
        for line in Path(path).read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                row = json.loads(line)
                rows[row[key]] = row
            except (json.JSONDecodeError, KeyError, TypeError):
                continue
    return rows
