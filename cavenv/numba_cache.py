"""Drop numba's on-disk caches when any source they may depend on has changed.

numba keeps a ``cache=True`` kernel's machine code beside its module (``__pycache__/*.nbi``, ``*.nbc``)
and checks only that module's own file when it loads it: a kernel that calls a compiled function of
another module, or reads its global constants (``N_PHASES``, say), is loaded as it was compiled, with
the other module's old code and values, after that module changed.  In an editable install this silently
runs old code.  :func:`drop_stale_caches` therefore stamps the sources of a package folder and of the
folders its kernels call into (path, size and modification time of every ``.py`` file) and, when the
stamp differs from the one stored with the package's caches, deletes every cache file of that package
before any of its kernels loads; numba then compiles afresh and caches again.  An installed wheel never
changes, so there this costs one stamp comparison (about a millisecond) per process (docs/design.md,
note 13).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

STAMP_NAME = "numba_sources.stamp"
CACHE_SUFFIXES = (".nbi", ".nbc")


def sources_stamp(folders: tuple[Path, ...]) -> str:
    """SHA-256 over (relative path, size, mtime in ns) of every ``.py`` file under ``folders``."""
    h = hashlib.sha256()
    for folder in folders:
        for path in sorted(folder.rglob("*.py")):
            st = path.stat()
            h.update(f"{folder.name}/{path.relative_to(folder).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def drop_stale_caches(folder: Path, depends_on: tuple[Path, ...] = ()) -> int:
    """Delete the numba cache files under ``folder`` unless the stamp stored with them
    (``folder/__pycache__/`` :data:`STAMP_NAME`) is the current stamp of the sources of ``folder`` and of
    the folders its kernels call into, ``depends_on``; then store the current one.  Returns how many
    files were deleted.  A folder that cannot be written (a read-only install, where numba caches
    elsewhere and the sources cannot change) is left as it is."""
    stamp_file = folder / "__pycache__" / STAMP_NAME
    stamp = sources_stamp((folder, *depends_on))
    try:
        if stamp_file.read_text() == stamp:
            return 0
    except OSError:
        pass
    dropped = 0
    for path in folder.rglob("__pycache__/*"):
        if path.suffix in CACHE_SUFFIXES:
            try:
                path.unlink()
                dropped += 1
            except OSError:
                pass
    try:
        stamp_file.parent.mkdir(exist_ok=True)
        tmp = stamp_file.with_name(f"{stamp_file.name}.{os.getpid()}.tmp")
        tmp.write_text(stamp)
        tmp.replace(stamp_file)
    except OSError:
        pass
    return dropped
