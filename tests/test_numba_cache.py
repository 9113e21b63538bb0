"""Tests of cavenv.numba_cache: numba's caches go when a source they may depend on changed."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from cavenv.numba_cache import STAMP_NAME, drop_stale_caches, sources_stamp

# a package whose cached kernel `g` (module b) reads a constant and calls a kernel of another module (a)
MODULE_A = "import numba\nN = {n}\n\n@numba.njit(cache=True)\ndef f():\n    return N\n"
MODULE_B = "import numba\nfrom .a import f\n\n@numba.njit(cache=True)\ndef g():\n    return f()\n"
RUN = textwrap.dedent("""
    import sys
    from pathlib import Path
    sys.path.insert(0, sys.argv[1])
    if sys.argv[2] == "guarded":
        from cavenv.numba_cache import drop_stale_caches
        drop_stale_caches(Path(sys.argv[1]) / "pkg")
    from pkg.b import g
    print(g())
""")


def _write_package(root: Path, n: int) -> None:
    pkg = root / "pkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(MODULE_A.format(n=n))
    (pkg / "b.py").write_text(MODULE_B)


def _g(root: Path, mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", RUN, str(root), mode], capture_output=True, text=True, check=True,
                         env={k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"})  # caches beside
    return int(out.stdout.strip())


def test_a_changed_callee_is_seen_only_with_the_guard(tmp_path):
    for mode, expected_after_change in (("bare", 3), ("guarded", 40)):
        root = tmp_path / mode
        root.mkdir()
        _write_package(root, 3)
        assert _g(root, mode) == 3  # compiled and cached
        _write_package(root, 40)  # a.py changes; b.py, whose cache holds f and N, does not
        # without the guard numba loads b's cache as compiled, with the old N: the hazard the guard removes
        assert _g(root, mode) == expected_after_change


def test_caches_are_dropped_once_per_change(tmp_path):
    src = tmp_path / "pkg"
    cache = src / "__pycache__"
    cache.mkdir(parents=True)
    (src / "m.py").write_text("x = 1\n")
    stamp = cache / STAMP_NAME
    for name in ("m.f-1.py311.nbi", "m.f-1.py311.1.nbc"):
        (cache / name).write_bytes(b"")
    (cache / "m.cpython-311.pyc").write_bytes(b"")
    assert drop_stale_caches(src) == 2  # no stamp yet: the caches are of unknown sources
    assert sorted(p.name for p in cache.iterdir()) == sorted([STAMP_NAME, "m.cpython-311.pyc"])
    assert stamp.read_text() == sources_stamp((src,))
    (cache / "m.f-1.py311.nbi").write_bytes(b"")  # numba caches again
    assert drop_stale_caches(src) == 0  # sources unchanged: kept
    (src / "m.py").write_text("x = 22\n")
    assert drop_stale_caches(src) == 1
    assert not (cache / "m.f-1.py311.nbi").exists()


def test_a_package_s_caches_go_when_a_package_it_calls_into_changed_and_only_its_own(tmp_path):
    own, other = tmp_path / "own", tmp_path / "other"
    for folder in (own, other):
        (folder / "__pycache__").mkdir(parents=True)
        (folder / "m.py").write_text("x = 1\n")
    assert drop_stale_caches(own, depends_on=(other,)) == 0  # nothing cached yet; the stamp is stored
    for folder in (own, other):
        (folder / "__pycache__" / "m.f-1.py311.nbi").write_bytes(b"")
    (other / "m.py").write_text("x = 22\n")
    assert drop_stale_caches(own, depends_on=(other,)) == 1
    assert not (own / "__pycache__" / "m.f-1.py311.nbi").exists()
    assert (other / "__pycache__" / "m.f-1.py311.nbi").exists()  # its caches are its own stamp's business


def test_a_folder_that_cannot_be_written_is_left_alone(tmp_path):
    src = tmp_path / "pkg"
    src.mkdir()
    (src / "m.py").write_text("x = 1\n")
    (src / "__pycache__").write_text("")  # the stamp's folder cannot be made
    assert drop_stale_caches(src) == 0
    assert (src / "__pycache__").is_file()
