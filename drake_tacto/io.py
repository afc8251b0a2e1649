"""Atomic file writes (a temporary file beside the target, then a rename) and checked JSON
reads."""

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once, at import: os.umask cannot be read without setting it


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> Path:
    """Write a file through ``write(fileobj)`` into a temporary file beside ``path``, then
    ``os.replace`` it onto ``path``. On any failure ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def write_atomically(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write text (UTF-8) or bytes to ``path`` atomically."""
    payload = data.encode() if isinstance(data, str) else data
    return atomic_write(path, lambda f: f.write(payload))


def read_json_mapping(path: str | os.PathLike[str], keys: tuple[str, ...] = ()) -> dict[str, Any]:
    """A JSON object from ``path`` holding ``keys``; ValueError naming the file (and key)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    for key in keys:
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r}")
    return data


def sha256_hex(data: bytes) -> str:
    """Hex SHA-256 digest of ``data``."""
    return hashlib.sha256(data).hexdigest()


def check_weights_digest(path: Path, sidecar: Path, expected: object) -> None:
    """ValueError when ``path``'s bytes do not have the digest its sidecar recorded
    (``expected``; None: a sidecar from before digests, not checked)."""
    if expected is None:
        return
    if sha256_hex(path.read_bytes()) != expected:
        raise ValueError(f"{path}: its bytes do not match the digest 'weights_sha256' in "
                         f"{sidecar}; the pair was not written together (an interrupted save?)")


def set_aside(folder: str | os.PathLike[str], names: tuple[str, ...]) -> Path | None:
    """Move the entries ``names`` of ``folder`` that exist into a new ``folder/replaced-<k>``
    (the first free k) and return it; None when there was nothing to move.

    A fresh training run uses this so that an earlier run's checkpoints and logs are kept
    but can no longer be resumed or appended to by mistake.
    """
    folder = Path(folder)
    present = [folder / n for n in names if (folder / n).exists()]
    if not present:
        return None
    k = 0
    while (folder / f"replaced-{k}").exists():
        k += 1
    target = folder / f"replaced-{k}"
    target.mkdir()
    for path in present:
        os.replace(path, target / path.name)
    return target


def open_npz(path: str | os.PathLike[str]) -> Any:
    """``np.load(path, allow_pickle=False)`` that must give an npz archive (use it in a
    ``with``); ValueError naming the file for anything else, e.g. a single ``.npy`` array."""
    import numpy as np

    loaded = np.load(path, allow_pickle=False)
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an npz archive (it holds a single "
                         f"{type(loaded).__name__})")
    return loaded
