"""The YAML presets shipped with the package: ``configs/`` in the checkout, ``cavftc/configs/`` when installed.

Every command reads its default config through :func:`preset_path`, so it runs from any folder after a
wheel install; the command line also takes a preset's name where it takes a config file
(``cavftc eval --config quick``, :func:`resolve_config`).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

# The preset folders, and the sub-folder a bare preset name of each kind of config is looked up in.
KINDS = {"plant": "", "eval": "eval", "train": "train"}


def presets_folder() -> Path:
    """The folder holding the presets, on disk (the package is installed unzipped, as pip does)."""
    anchor = resources.files("cavftc.configs") / "reproduce.yaml"  # a file of the folder, on disk if installed so
    path = Path(str(anchor)).parent
    if not (path / "reproduce.yaml").is_file():
        raise FileNotFoundError(f"the cavftc presets are not on disk at {path}: reinstall cavftc unzipped "
                                "(pip install, not a zipped egg)")
    return path


def preset_path(name: str) -> Path:
    """The file of preset ``name``, a path inside the presets folder (``"reproduce.yaml"``,
    ``"eval/quick.yaml"``, ``"train/default.yaml"``).

    :raises FileNotFoundError: no such preset; the message lists the presets there are."""
    path = presets_folder() / name
    if not path.is_file():
        raise FileNotFoundError(f"no preset {name!r}; the presets are {', '.join(available())}")
    return path


def available() -> list[str]:
    """Every preset, as the names :func:`preset_path` takes (sorted)."""
    root = presets_folder()
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*.yaml"))


def resolve_config(text: str | Path, kind: str = "plant") -> Path:
    """A config named on the command line: a path as given (if it is a file, or has a folder part), else the
    preset of that bare name (``"quick"`` or ``"quick.yaml"`` of ``kind="eval"`` is ``eval/quick.yaml``; a
    folder of that name in the working directory, an eval's output say, does not hide the preset).

    :raises FileNotFoundError: a bare name that is neither a file nor a preset of ``kind``; the message
        lists the presets of that kind."""
    if kind not in KINDS:
        raise ValueError(f"kind: {kind!r}; expected one of {list(KINDS)}")
    path = Path(text)
    if path.is_file() or path.parent != Path("."):
        return path
    name = path.name if path.suffix == ".yaml" else f"{path.name}.yaml"
    candidate = presets_folder() / KINDS[kind] / name
    if candidate.is_file():
        return candidate
    of_kind = [Path(p).stem for p in available() if Path(p).parent.as_posix() == (KINDS[kind] or ".")]
    raise FileNotFoundError(f"{text}: no such file, and no {kind} preset of that name ({kind} presets: "
                            f"{', '.join(of_kind)})")
