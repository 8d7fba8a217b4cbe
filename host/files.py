"""Typed files: atomic writes and validated reads, so no save loses data."""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from rpgrip.host.errors import RpgripError


class FileFormatError(RpgripError):
    """A file is missing, unreadable, corrupt, or of another kind or version."""


def _write_atomic(path: str | Path, mode: str, write: Callable[[IO[Any]], None]) -> Path:
    """Run `write` on a temporary file next to `path`, fsync, then rename it over
    `path`: a crash mid-write leaves the old file intact, never a half-written one.
    The file gets the permissions the umask gives a new file (mkstemp's are 0600,
    which a lab's other accounts could not read)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write bytes atomically (`_write_atomic`)."""

    def write(f: IO[Any]) -> None:
        f.write(data)

    return _write_atomic(path, "wb", write)


def write_json_atomic(path: str | Path, data: dict[str, Any]) -> Path:
    """Write JSON atomically (`_write_atomic`)."""

    def write(f: IO[Any]) -> None:
        json.dump(data, f, indent=2, sort_keys=True, allow_nan=False)
        f.write("\n")

    return _write_atomic(path, "w", write)


def print_and_write_json(path: str | Path | None, result: dict[str, Any]) -> None:
    """Print a command's JSON result and, if asked, write it atomically to `path`."""
    print(json.dumps(result, indent=2, sort_keys=True))
    if path:
        write_json_atomic(path, result)


def load_json_file(
    path: str | Path, error: type[FileFormatError] = FileFormatError, missing: str = "no such file"
) -> Any:
    """A JSON file's content; `error` (a FileFormatError) for a missing file (with
    `missing` as the message) or one that is not readable JSON."""
    p = Path(path)
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise error(f"{p}: {missing}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{p}: not a readable JSON file ({exc})") from exc


def read_json(path: str | Path, kind: str, version: int) -> dict[str, Any]:
    """Read a JSON file written for `kind` at `version`, or raise FileFormatError."""
    p = Path(path)
    data = load_json_file(p)
    if not isinstance(data, dict) or data.get("kind") != kind:
        got = data.get("kind") if isinstance(data, dict) else type(data).__name__
        raise FileFormatError(f"{p}: expected a '{kind}' file, found {got!r}")
    if data.get("version") != version:
        raise FileFormatError(
            f"{p}: '{kind}' version {data.get('version')!r}, this SDK reads version {version}"
        )
    return data


def write_npz_atomic(path: str | Path, meta: dict[str, Any], arrays: Mapping[str, Any]) -> Path:
    """One compressed .npz of `arrays` with the JSON `meta` inside (no pickles),
    written atomically (`_write_atomic`). OSError and a non-JSON-safe `meta`
    (ValueError, TypeError) propagate."""
    text = json.dumps(meta, sort_keys=True, allow_nan=False)
    payload: dict[str, Any] = {"meta": np.array(text), **arrays}
    return _write_atomic(path, "wb", lambda f: np.savez_compressed(f, **payload))


def read_npz(
    path: str | Path, kind: str, versions: Sequence[int], what: str, hint: str = ""
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(meta, arrays) of a file written by `write_npz_atomic` for `kind` at one of
    `versions`; FileFormatError (saying `what` the file should be, and `hint` on a
    version it cannot read) for a missing, corrupt, other-kind or other-version file."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise FileFormatError(f"{p}: no such {what} file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise FileFormatError(f"{p}: not a readable {what} file ({e})") from e
    try:
        meta = json.loads(str(data.pop("meta")))
    except (KeyError, ValueError) as e:
        raise FileFormatError(f"{p}: no readable metadata ({e})") from e
    if not isinstance(meta, dict) or meta.get("kind") != kind:
        got = meta.get("kind") if isinstance(meta, dict) else type(meta).__name__
        raise FileFormatError(f"{p}: expected a {kind!r} file, found {got!r}")
    if meta.get("version") not in versions:
        raise FileFormatError(
            f"{p}: {what} format version {meta.get('version')!r}, this rpgrip reads "
            f"version {', '.join(map(str, versions))}" + (f": {hint}" if hint else "")
        )
    return meta, data
