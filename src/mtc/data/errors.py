"""The one error type of the data pipeline: it always names the scene and the file."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """A scene that cannot be used as it is. ``str()`` reads ``scene 000123: path/to/file: what is wrong``.

    ``kind``: what is wrong without this scene's particulars (hashes, sizes), so that a report can
    say once what many scenes share (``mtc-data check`` over a cache of another dataset); default
    the message."""

    def __init__(self, message: str, scene_id: str | None = None, path: str | Path | None = None,
                 kind: str | None = None):
        self.scene_id = scene_id
        self.path = Path(path) if path is not None else None
        self.reason = message
        self.kind = kind or message
        parts = []
        if scene_id is not None:
            parts.append(f"scene {scene_id}")
        if path is not None:
            parts.append(str(path))
        parts.append(message)
        super().__init__(": ".join(parts))

    def __reduce__(self):
        # Pickled by the process pools of mtc-data (cache, convert, check): the default would rebuild
        # the error from its formatted message alone, losing scene_id and path.
        return (type(self), (self.reason, self.scene_id, self.path, self.kind))


def first_few(items, limit: int = 5, separator: str = ", ", noun: str = "") -> str:
    """``a, b, c, d, e and 7 more`` (``noun``: ``and 7 more scenes``): a message names a few of many."""
    items = [str(item) for item in items]
    shown = separator.join(items[:limit])
    more = f" and {len(items) - limit} more{f' {noun}' if noun else ''}" if len(items) > limit else ""
    return shown + more


def depth_file_error(error: OSError, scene_id: str, path: Path) -> DataError:
    """A depth .mat that cannot be opened or stat-ed, in the same words wherever that happens (the
    reader's read, the point cache's stat before it)."""
    if isinstance(error, FileNotFoundError):
        return DataError("depth file is missing", scene_id, path)
    return DataError(f"cannot read depth .mat ({error.strerror or error})", scene_id, path)
