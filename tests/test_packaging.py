"""The package as a user installs it: a wheel in a fresh venv runs the main job and the env from an empty
folder, claims no generic top-level import name, and finds its presets through :mod:`cavftc.presets`."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from cavftc import presets

ROOT = Path(__file__).resolve().parent.parent
SOURCES = ("cavenv", "cavftc", "controllers", "training", "eval", "configs")


def _build_wheel(work: Path) -> Path:
    """Build the wheel from a copy of the sources (the checkout gets no build/ folder)."""
    src = work / "src"
    for name in SOURCES:
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                    "--disable-pip-version-check", "-w", str(work / "dist"), str(src)], check=True)
    return next((work / "dist").glob("cavftc-*.whl"))


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv holding the wheel (its dependencies are this venv's, through a .pth line, so the test
    needs no network); returns (the venv's python, an empty folder to run in)."""
    work = tmp_path_factory.mktemp("wheel")
    wheel = _build_wheel(work)
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet", "--no-deps",
                    "--no-index", "--disable-pip-version-check", str(wheel)], check=True)
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # a plain path line: the dev venv's .pth files (its editable cavftc) are not run from there
    (site / "dependencies_of_the_test.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    empty = work / "empty"
    empty.mkdir()
    return python, empty, wheel, site


def _run(installed, *argv: str, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    python, empty, _, _ = installed
    env = {**{k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}, **(env or {})}
    return subprocess.run([str(python), *argv], cwd=empty, env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)


def test_the_wheel_holds_two_top_level_names_and_every_preset(installed):
    _, _, wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"cavenv", "cavftc"}, top
    shipped = sorted(n.removeprefix("cavftc/configs/") for n in names
                     if n.startswith("cavftc/configs/") and n.endswith(".yaml"))
    assert shipped == presets.available()
    assert "cavftc/controllers/policies/cloned_default.npz" in names


def test_after_warmup_the_env_and_a_rollout_compile_nothing(installed):
    """``cavftc warmup`` on the fresh install (a cold numba cache) caches every kernel the env and a rollout
    use: with numba's cache report on, a first reset, step and rollout then save no new machine code."""
    python, _, _, _ = installed
    done = _run(installed, str(python.parent / "cavftc"), "warmup")
    assert done.returncode == 0 and "numba kernels compiled and cached" in done.stdout, done.stderr
    code = ("from cavenv import cavftc_v0, rollout, make_config\n"
            "from cavftc.presets import preset_path\n"
            "env = cavftc_v0.parallel_env()\n"
            "env.reset(seed=1)\n"
            "env.step({a: env.action_space(a).sample() for a in env.agents})\n"
            "rollout(make_config(preset_path('paper.yaml'), horizon=5.0), None, seed=3)\n")
    first = _run(installed, "-c", code, env={"NUMBA_DEBUG_CACHE": "1"})
    assert first.returncode == 0, first.stderr
    assert "data saved" not in first.stdout + first.stderr, first.stdout[-2000:]
    assert "data loaded" in first.stdout + first.stderr  # the report is on, and the kernels came from the cache


def test_the_installed_package_runs_the_env_from_an_empty_folder(installed):
    _, _, _, site = installed
    code = ("import sys, cavenv, cavftc.eval, cavftc.controllers\n"
            "from cavenv import cavftc_v0\n"
            "from cavftc.presets import preset_path\n"
            "from cavftc.controllers.learned import LearnedPolicy\n"
            "env = cavftc_v0.parallel_env(config=str(preset_path('paper.yaml')))\n"
            "obs, info = env.reset(seed=0)\n"
            "obs, rew, term, trunc, info = env.step({a: env.action_space(a).sample() for a in env.agents})\n"
            "LearnedPolicy.shipped()\n"
            "import json\n"
            "print(json.dumps({'files': [cavenv.__file__, cavftc.eval.__file__, str(preset_path('eval/quick.yaml'))],\n"
            "                  'generic': [m for m in ('eval', 'training', 'controllers') if m in sys.modules],\n"
            "                  'agents': len(obs)}))\n")
    done = _run(installed, "-c", code)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert all(f.startswith(str(site)) for f in seen["files"]), seen["files"]
    assert seen["generic"] == [] and seen["agents"] > 0


def test_the_installed_command_reproduces_from_an_empty_folder(installed):
    python, empty, _, _ = installed
    done = _run(installed, str(python.parent / "cavftc"), "reproduce", "--out", "repro")
    assert done.returncode == 0, done.stderr
    assert (empty / "repro" / "summary.md").is_file()
    bad = _run(installed, str(python.parent / "cavftc"), "eval", "--config", "nosuch", "--out", "x")
    assert bad.returncode == 2
    assert "no eval preset of that name (eval presets: compare, full" in bad.stderr


def test_a_preset_name_or_a_path_resolves(tmp_path, monkeypatch):
    assert presets.resolve_config("quick", "eval") == presets.preset_path("eval/quick.yaml")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "compare").mkdir()  # an eval's output folder named as the preset does not hide it
    assert presets.resolve_config("compare", "eval") == presets.preset_path("eval/compare.yaml")
    assert presets.resolve_config("default.yaml", "train") == presets.preset_path("train/default.yaml")
    mine = tmp_path / "quick.yaml"
    mine.write_text("{}")
    assert presets.resolve_config(mine, "eval") == mine  # a file as given beats a preset
    assert presets.resolve_config("some/folder/x.yaml") == Path("some/folder/x.yaml")  # the command says why
    with pytest.raises(FileNotFoundError, match="no plant preset of that name .*paper, poisson"):
        presets.resolve_config("papr")
    with pytest.raises(FileNotFoundError, match="no preset 'eval/nope.yaml'; the presets are all_way_stop.yaml"):
        presets.preset_path("eval/nope.yaml")
    with pytest.raises(ValueError, match="kind: 'sweep'; expected one of"):
        presets.resolve_config("quick", "sweep")


def test_no_module_imports_a_generic_top_level_name():
    """The checkout's folders are importable by their bare names from the repo root; no code may use them."""
    import ast

    bare = ("eval", "training", "controllers", "configs")
    found = []
    for path in sorted(ROOT.glob("*/**/*.py")):
        if path.parts[len(ROOT.parts)] in (".venv", ".venv-rllib", "out", "build", "site"):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                     else [])
            found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.split(".")[0] in bare]
    assert found == []
