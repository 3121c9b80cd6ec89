"""Atomic files: a reader sees either the previous content or the new one, never a part.

Every file the experiments write goes through :func:`atomic_write`: the bytes are written to a
temporary file in the *same* folder, flushed and ``fsync``-ed, then moved over the target with
:func:`os.replace` (atomic on POSIX within one file system), and the folder itself is
``fsync``-ed so the rename survives a power cut. A process killed at any point leaves at worst
a stray temporary file, which readers ignore (:func:`is_temporary`).

**Temporary files are per writer**: ``.{target name}.tmp-{host}_{pid}_{random}`` names the
host and process that writes it. Only that writer removes it (when its write fails);
:func:`clean_temporary` removes only the temporaries of writers that are gone (a process of
this host that no longer runs, or a name without a writer, from an earlier version), never
those of a live process or of another host.

Reads name the file they failed on: :func:`read_json` and :func:`read_npz` raise
:class:`CorruptFileError` (a ``ValueError`` with the path) for content that does not parse.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import socket
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = [
    "TEMP_MARKER",
    "CorruptFileError",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_npz",
    "clean_temporary",
    "is_temporary",
    "read_json",
    "read_npz",
    "temporary_writer",
]

TEMP_MARKER = ".tmp-"
"""Temporary files are named ``.{target name}.tmp-{host}_{pid}_{random}`` beside their target."""


class CorruptFileError(ValueError):
    """A file that exists but cannot be read as what it should be; the message names it.

    ``path`` is the file and ``reason`` what is wrong with it. The ``birl`` command ends with
    a one-line error and exit status :attr:`exit_status` on it.
    """

    exit_status = 1

    def __init__(self, path, message: str):
        self.path = str(path)
        self.reason = message
        super().__init__(f"{self.path!r}: {message}")


def _host_tag() -> str:
    """This host's name as it appears in temporary file names (no ``_``)."""
    name = re.sub(r"[^A-Za-z0-9.-]", "-", socket.gethostname() or "host")
    return name[:40] or "host"


_HOST = _host_tag()


def _file_mode() -> int:
    """``0o666`` less the process's umask: the mode ``open()`` would give a new file."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


_MODE = _file_mode()


def is_temporary(path) -> bool:
    """Whether ``path`` names a temporary file of :func:`atomic_write`."""
    name = Path(path).name
    return name.startswith(".") and TEMP_MARKER in name


def temporary_writer(path) -> tuple[str, int] | None:
    """``(host, pid)`` of the process writing the temporary file ``path``.

    ``None`` when the name does not say (a temporary of an earlier version, or not a
    temporary file at all).

    Examples
    --------
    >>> temporary_writer(".t0001.json.tmp-node7_4242_k3j_x9")
    ('node7', 4242)
    >>> temporary_writer(".t0001.json.tmp-k3jx9") is None
    True
    """
    name = Path(path).name
    if not is_temporary(name):
        return None
    tail = name.rsplit(TEMP_MARKER, 1)[1]
    parts = tail.split("_", 2)
    if len(parts) < 3 or not parts[0] or not parts[1].isdigit():
        return None
    return parts[0], int(parts[1])


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    except OSError:
        return True  # cannot tell: leave its files alone
    return True


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. a platform without directory handles
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path, write: Callable[[str], None]) -> Path:
    """Create or replace ``path`` atomically.

    Parameters
    ----------
    path : str or PathLike
        The target; its folder is created if needed.
    write : callable
        ``write(tmp_path)`` writes the complete content to the temporary file ``tmp_path``
        (a path in the target's folder; it exists and is empty when ``write`` is called).

    Returns
    -------
    pathlib.Path
        The target.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{target.name}{TEMP_MARKER}{_HOST}_{os.getpid()}_"
    fd, tmp = tempfile.mkstemp(prefix=prefix, dir=target.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, _MODE)  # mkstemp creates 0600; the target gets the usual mode
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with _suppress_oserror():
            os.unlink(tmp)
        raise
    _fsync_dir(target.parent)
    return target


class _suppress_oserror:
    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        return kind is not None and issubclass(kind, OSError)


def _json_default(obj):
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write a {type(obj).__name__} as JSON: {obj!r}")


def _clean_floats(obj):
    """NaN and ±inf become ``None`` (JSON has no such numbers)."""
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean_floats(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean_floats(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean_floats(obj.tolist())
    return obj


def atomic_write_json(path, obj) -> Path:
    """Write ``obj`` as indented JSON atomically (NaN/inf as ``null``, numpy as Python)."""
    text = json.dumps(_clean_floats(obj), indent=1, sort_keys=True, default=_json_default)

    def write(tmp):
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")

    return atomic_write(path, write)


def atomic_write_npz(path, arrays: dict[str, np.ndarray]) -> Path:
    """Write numpy arrays as an uncompressed ``.npz`` archive atomically."""
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    data = buf.getvalue()

    def write(tmp):
        with open(tmp, "wb") as fh:
            fh.write(data)

    return atomic_write(path, write)


def read_json(path):
    """Parse a JSON file written by :func:`atomic_write_json`.

    Raises
    ------
    CorruptFileError
        The file is empty, truncated or not JSON (the message names it).
    OSError
        The file cannot be opened (``FileNotFoundError``, ``IsADirectoryError``, ...).
    """
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except UnicodeDecodeError as err:
        raise CorruptFileError(path, f"not a UTF-8 JSON file ({err})") from err
    if not text.strip():
        raise CorruptFileError(path, "the file is empty (a write that did not finish?)")
    try:
        return json.loads(text)
    except ValueError as err:
        raise CorruptFileError(path, f"not valid JSON ({err}); truncated or damaged") from err


def read_npz(path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` archive (no pickles), read into memory.

    Raises
    ------
    CorruptFileError
        The file is not a readable ``.npz`` archive (empty, truncated, damaged); the message
        names it and the underlying error (``BadZipFile``, ``EOFError``, ...).
    OSError
        The file cannot be opened (``FileNotFoundError``, ``IsADirectoryError``, ...).
    """
    with open(path, "rb"):  # OSErrors of the file itself keep their type
        pass
    try:
        with np.load(path, allow_pickle=False) as f:
            if not hasattr(f, "files"):
                raise ValueError("a .npy array, not an .npz archive")
            return {k: f[k] for k in f.files}
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        raise CorruptFileError(
            path, f"not a readable .npz archive ({type(err).__name__}: {err})"
        ) from err


def clean_temporary(folder) -> int:
    """Remove the temporary files left under ``folder`` by writers that are gone.

    A temporary file is removed when its writer (:func:`temporary_writer`) is a process of
    this host that no longer runs, or when its name does not say (an earlier version's
    temporaries). Temporaries of a live process, this one included, or of another host are
    left alone: only their writer removes them. Returns how many files were removed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    count = 0
    for root, _, files in os.walk(folder):
        for name in files:
            if not is_temporary(name):
                continue
            writer = temporary_writer(name)
            if writer is not None and (writer[0] != _HOST or _pid_alive(writer[1])):
                continue
            with _suppress_oserror():
                os.unlink(os.path.join(root, name))
                count += 1
    return count
