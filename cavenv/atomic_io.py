"""Atomic file writes: nothing half-written is ever seen under the final name.

Everything the project writes (trajectories, summaries, figures' data, GIFs, benchmark JSON)
goes through :func:`atomic_write`: a temporary file in the target folder, flushed, given the
usual 0644 permissions, then moved into place with :func:`os.replace`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], None]) -> Path:
    """Create parent folders, call ``write(binary_file)`` on a temporary file, move it to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write(path, lambda fh: fh.write(text.encode()))


def write_json(path: str | os.PathLike, data: Any, **kwargs: Any) -> Path:
    """Write JSON (indented, with a final newline) atomically; kwargs go to :func:`json.dumps`."""
    return write_text(path, json.dumps(data, indent=2, **kwargs) + "\n")
