"""Pickle-free ``.npz`` storage shared by the stage contracts.

Every contract file holds a ``schema`` entry such as ``"HumanMotion/1"``; loading
checks it, refuses object arrays (``allow_pickle=False``) and reports problems as
``ContractError`` naming the file. Writes go to a temporary file that is renamed
into place, so a failed write never leaves a half-written contract.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from parco.errors import ContractError


def atomic_write_bytes(path: str | os.PathLike, write) -> None:
    """Call ``write(fileobj)`` on a temp file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npz(path: str | os.PathLike, schema: str, arrays: Mapping[str, Any]) -> None:
    """Save arrays and scalars (str, int, float, bool) plus the schema, atomically, no pickle."""
    payload = {"schema": np.asarray(schema)}
    for key, value in arrays.items():
        if value is None:
            continue
        arr = np.asarray(value)
        if arr.dtype == object:
            raise TypeError(f"{key}: object arrays cannot be saved without pickle")
        payload[key] = arr
    atomic_write_bytes(path, lambda f: np.savez(f, **payload))


def load_npz(path: str | os.PathLike, schema: str, older: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Load a contract file, checking that it exists, is an npz and has the given schema (or one of
    the ``older`` schemas its reader still accepts)."""
    path = Path(path)
    if not path.is_file():
        raise ContractError(path, f"no such file; expected a {schema} .npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except ValueError:
        raise ContractError(path, f"cannot read as a pickle-free .npz (not a zip archive, or it holds "
                                  f"pickled objects, which are refused); expected a {schema} file") from None
    except (OSError, EOFError) as exc:
        raise ContractError(path, f"cannot read as .npz ({exc}); expected a {schema} file") from None
    got = str(data.pop("schema", "none"))
    if got != schema and got not in older:
        also = f" (or the older {', '.join(map(repr, older))})" if older else ""
        raise ContractError(path, f"schema is {got!r}, expected {schema!r}{also}")
    return data


def scalar(data: Mapping[str, np.ndarray], key: str, path, kind=str):
    """Read a 0-d entry of a loaded contract as ``kind``; ``ContractError`` when missing."""
    if key not in data:
        raise ContractError(path, f"missing field {key!r}")
    return kind(data[key].item() if data[key].ndim == 0 else data[key])


def save_json(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON atomically (sorted keys off, 2-space indent, NaN refused)."""
    text = json.dumps(obj, indent=2, allow_nan=False)
    atomic_write_bytes(path, lambda f: f.write(text.encode() + b"\n"))


def load_json(path: str | os.PathLike, schema: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ContractError(path, f"no such file; expected a {schema} JSON file")
    try:
        obj = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ContractError(path, f"not valid JSON ({exc})") from None
    if not isinstance(obj, dict) or obj.get("schema") != schema:
        got = obj.get("schema") if isinstance(obj, dict) else type(obj).__name__
        raise ContractError(path, f"schema is {got!r}, expected {schema!r}")
    return obj
