"""A fingerprint of the code a sweep cell runs, part of every cell key (:mod:`cavftc.eval.sweep_engine`).

A stored cell is reused only when it was computed by the same code: the SHA-256 of

* every Python module of ``cavenv`` and ``cavftc`` (controllers, training, eval), each reduced to its syntax
  tree without docstrings (``ast.dump``), so comments, docstrings and formatting do not count and every
  other change does (a default, a constant, a line of a model);
* the bytes of every shipped policy file (``cavftc/controllers/policies/*.npz``);
* the versions of Python and of the numerical libraries a result depends on (numpy, scipy, numba, OSQP;
  highway-env and SUMO for their plants).

No hand-kept version number is involved: any change recomputes.  Computed once per process (about
0.3 s).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
import sys
from importlib import metadata
from pathlib import Path

# the packages whose source a result depends on -> their sub-folders hashed as packages of their own (installed,
# cavftc/ holds the others; in the checkout they are top-level folders) or not at all (the presets: a cell's
# key holds its whole config)
PACKAGES = {"cavenv": (), "cavftc": ("controllers", "training", "eval", "configs"), "cavftc.controllers": (),
            "cavftc.training": (), "cavftc.eval": ()}
# the distributions whose versions a result depends on
DISTRIBUTIONS = ("numpy", "scipy", "numba", "osqp", "highway-env", "eclipse-sumo")


def source_digest(text: str, where: str = "<source>") -> str:
    """SHA-256 of a module's syntax tree without docstrings (comments and formatting never reach it)."""
    tree = ast.parse(text, where)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.dump(tree, include_attributes=False).encode()).hexdigest()


def folder_digest(folder: Path, exclude: tuple[str, ...] = ()) -> str:
    """SHA-256 over the folder's Python modules (as :func:`source_digest`) and policy files, by relative path,
    leaving out the sub-folders ``exclude``."""
    h = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if "__pycache__" in rel.parts or (len(rel.parts) > 1 and rel.parts[0] in exclude) or not path.is_file():
            continue
        if path.suffix == ".py":
            digest = source_digest(path.read_text(encoding="utf-8"), str(path))
        elif path.suffix == ".npz":
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
        else:
            continue
        h.update(f"{rel.as_posix()}\0{digest}\n".encode())
    return h.hexdigest()


def _package_folder(name: str) -> Path:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(f"{name}: not an installed package")
    return Path(next(iter(spec.submodule_search_locations)))


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


@functools.cache
def code_fingerprint() -> str:
    """The fingerprint of the module docstring (64 hex digits), computed once per process."""
    h = hashlib.sha256()
    for name, exclude in PACKAGES.items():
        h.update(f"{name}\0{folder_digest(_package_folder(name), exclude)}\n".encode())
    h.update(f"python\0{sys.version_info.major}.{sys.version_info.minor}\n".encode())
    for dist in DISTRIBUTIONS:
        h.update(f"{dist}\0{_version(dist)}\n".encode())
    return h.hexdigest()
