"""Atomic file writes: a crash never leaves a truncated file where a good one stood.

Everything mtc writes that a later run reads (caches, checkpoints, reports, pictures) goes through
:func:`atomic_write`: the data is written to a temporary file in the same folder, flushed, and
renamed over the target in one step (``os.replace`` is atomic on POSIX and Windows).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import tokenize
import zipfile
import zlib
from pathlib import Path
from typing import IO, Iterator

# What np.load of a damaged .npy / .npz raises, besides the file errors: numpy parses the header with
# tokenize and ast (TokenError, SyntaxError), an .npz is a zip archive (BadZipFile, KeyError of a
# member, NotImplementedError of a garbled compression method) whose members zlib inflates
# (zlib.error). 130 of 1152 single-bit flips of an .npy's header escaped (ValueError, OSError, EOFError).
ARRAY_FILE_ERRORS = (OSError, ValueError, EOFError, KeyError, SyntaxError, NotImplementedError, tokenize.TokenError,
                     zlib.error, zipfile.BadZipFile)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb", encoding: str | None = None,
                 exclusive: bool = False) -> Iterator[IO]:
    """``with atomic_write(path) as stream: ...`` -- the file appears at ``path`` only on success.
    ``exclusive``: only where ``path`` does not exist, else FileExistsError (``path`` untouched),
    decided by the last step, a hard link, which of two writers creating the file at once only one wins."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, mode, encoding=encoding if "b" not in mode else None) as stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temporary, 0o666 & ~umask)
        if not exclusive:
            os.replace(temporary, path)
        else:
            try:
                os.link(temporary, path)
            except FileExistsError:
                raise
            except OSError:  # no hard links on this file system (FAT, some network ones): a check, then the rename
                if path.exists():
                    raise FileExistsError(17, "File exists", str(path)) from None
                os.replace(temporary, path)
            else:
                os.unlink(temporary)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_write(path, "wb") as stream:
        stream.write(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    with atomic_write(path, "w", encoding="utf-8") as stream:
        stream.write(text)
    return Path(path)


def unwritable_folder_problem(folder: Path) -> str | None:
    """Why ``folder`` could not be created and written (None: it can), found without creating it."""
    existing = folder
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        return f"{existing} is not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is not writable"
    return None
