"""The ``cavftc`` command line: ``cavftc run``, ``reproduce``, ``uncertainty``, ``safety``, ``eval``, ``train``,
``warmup``, ``bench``."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path


def _int_from(lo: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``lo``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value} is below {lo}; expected an integer >= {lo}")
        return value
    return parse


def _preset_or_file(text: str, kind: str) -> Path:
    """A config file as given, else the shipped preset of that name (:func:`cavftc.presets.resolve_config`)."""
    from cavftc.presets import resolve_config

    try:
        return resolve_config(text, kind)
    except FileNotFoundError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _config_file(text: str) -> Path:
    """An argparse type: a YAML file, or a preset's name, holding a valid config (checked here, loaded by
    the command)."""
    from cavenv.config import CAVConfig

    path = _preset_or_file(text, "plant")
    try:
        CAVConfig.from_yaml(path)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text}: {exc.strerror}; expected a YAML config file") from None
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return path


def _train_config_file(text: str):
    """An argparse type: a YAML training config or a train preset's name
    (:class:`cavftc.training.train_config.TrainConfig`), loaded."""
    from cavftc.training.train_config import TrainConfig

    try:
        return TrainConfig.from_yaml(_preset_or_file(text, "train"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _eval_config_file(text: str):
    """An argparse type: an eval config YAML or an eval preset's name
    (:class:`cavftc.eval.eval_sweep.EvalConfig`), loaded and validated."""
    from .eval_sweep import EvalConfig

    try:
        return EvalConfig.from_yaml(_preset_or_file(text, "eval"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _writable(folder: Path, text: str) -> None:
    """Raise ``ArgumentTypeError`` unless ``folder`` is, or can be made as, a writable folder."""
    base = next(p for p in (folder, *folder.absolute().parents) if os.path.exists(p))
    if not os.path.isdir(base):
        raise argparse.ArgumentTypeError(f"{text}: {base} is a file, not a folder")
    if not os.access(base, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: the folder {base} is not writable")


def _out_folder(text: str) -> Path:
    """An argparse type: an output folder that exists or can be made, and is writable."""
    path = Path(text)
    if os.path.exists(path) and not os.path.isdir(path):
        raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
    _writable(path, text)
    return path


def _out_file(text: str) -> Path:
    """An argparse type: an output file in a folder that exists or can be made, and is writable."""
    path = Path(text)
    if os.path.isdir(path):
        raise argparse.ArgumentTypeError(f"{text} is a folder; expected a file name")
    _writable(path.parent, text)
    return path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cavftc", description="Collaborative fault-tolerant control of CAVs "
                                "at a non-signalized intersection.")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the paper's example (Sec. VI) and save a summary and pictures")
    run.add_argument("--config", type=_config_file, default=None,
                     help="YAML config or preset name (default: paper, the paper's example)")
    run.add_argument("--seed", type=_int_from(0), default=0, help="scenario seed (default 0)")
    run.add_argument("--out", type=_out_folder, default=Path("out/run"), help="output folder (default out/run)")
    run.add_argument("--gif", action="store_true", help="also save the episode as an animated GIF")
    run.add_argument("--controller", default="nominal", metavar="NAME",
                     help="a controller of cavftc eval's: nominal (default), ftc, ftc_paper, cbf_qp, learned, ...")
    run.add_argument("--plant", choices=("kernel", "highway"), default="kernel",
                     help="our plant (default) or highway-env's vehicles (extra 'highway'; GIF drawn by highway-env)")

    rep = sub.add_parser("reproduce", help="the paper's example with and without FTC: figures 5-8 and a summary")
    rep.add_argument("--out", type=_out_folder, default=Path("out/reproduce"),
                     help="output folder (default out/reproduce)")
    rep.add_argument("--config", type=_config_file, default=None,
                     help="YAML config or preset name (default: reproduce)")
    rep.add_argument("--seed", type=_int_from(0), default=None, help="scenario seed (default 688)")

    unc = sub.add_parser("uncertainty", help="diagnosis and FTC safety against V2V packet drops and delays")
    unc.add_argument("--out", type=_out_folder, default=Path("out/uncertainty"),
                     help="output folder; runs already in it are reused (default out/uncertainty)")
    unc.add_argument("--config", type=_config_file, default=None,
                     help="YAML config or preset name (default: uncertainty)")
    unc.add_argument("--seeds", type=_int_from(1), default=5, help="noise and channel draws per point (default 5)")
    unc.add_argument("--workers", type=_int_from(1), default=2, help="worker processes (default 2)")

    saf = sub.add_parser("safety", help="FTC against no FTC on fresh random fault draws: collisions, speeding, "
                         "false alarms with 95 %% intervals")
    saf.add_argument("--draws", type=_int_from(1), default=1000, help="random draws, each run with and without FTC "
                     "(default 1000)")
    saf.add_argument("--root-seed", type=_int_from(0), default=4242, help="root seed of the draws (default 4242, fixed "
                     "before any tuning)")
    saf.add_argument("--out", type=_out_folder, default=Path("out/safety"),
                     help="output folder; cells already in it are reused (default out/safety)")
    saf.add_argument("--workers", type=_int_from(1), default=2, help="worker processes (default 2)")

    ev = sub.add_parser("eval", help="controllers x scenarios x seeds from an eval config: tables with 95 %% "
                        "intervals, paired differences, plots, episodes.parquet")
    ev.add_argument("--config", type=_eval_config_file, required=True,
                    help="eval config YAML, or a preset's name: quick, compare, schedulers, full, highway, "
                    "highway_example")
    ev.add_argument("--out", type=_out_folder, required=True, help="output folder; cells already in it are reused")
    ev.add_argument("--workers", type=_int_from(1), default=2,
                    help="worker processes, or the CPUs of a local Ray (default 2)")
    ev.add_argument("--backend", choices=("local", "ray"), default="local",
                    help="local process pool (default) or Ray tasks (extra 'ray')")
    ev.add_argument("--address", default=None, help="Ray cluster address for --backend ray (default: a local Ray)")

    tr = sub.add_parser("train", help="train the set-point law h(X_j) of (18) by PPO or by cloning the CBF-QP "
                        "(the config's method; needs the 'rl' extra)")
    tr.add_argument("--config", type=_train_config_file, default="default",
                    help="training YAML or preset name: default (the default: cloning of the CBF-QP on "
                         "cavftc_v1's observation, then PPO from the clone; ~29 min), cloning (the shipped clone)")
    tr.add_argument("--out", type=_out_folder, default=Path("out/train"), help="output folder (default out/train)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")

    sub.add_parser("warmup", help="compile and cache the numba kernels once after an install (~1 min), so that "
                   "the first run starts at once")

    bench = sub.add_parser("bench", help="measure simulator speed and compare with other simulators")
    bench.add_argument("--out", type=_out_file, default=Path("out/bench.json"),
                       help="JSON output (default out/bench.json)")
    bench.add_argument("--quick", action="store_true", help="shorter measurements (for tests)")
    bench.add_argument("--skip-external", action="store_true", help="do not measure highway-env and SUMO")
    bench.add_argument("--only", type=lambda text: text.split(","), default=None, metavar="SECTION[,SECTION...]",
                       help="measure only these sections: env, rollout, kernel, numpy, batched, limits, uncertain, "
                            "vector, ppo, reproduce, ftc-cost, scaling, highway-env, highway-bridge, sumo")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run ``cavftc argv``; return the exit status (2, with a message, for bad input)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse printed the usage and the error (or the help)
        return int(exc.code or 0)
    try:
        if args.command == "run":
            from .run_example import run_example

            try:
                run_example(config=args.config, seed=args.seed, out_dir=args.out, gif=args.gif,
                            controller=args.controller, plant=args.plant)
            except ImportError as exc:  # --plant highway without the extra
                raise ValueError(str(exc)) from None
        elif args.command == "reproduce":
            from .reproduce import REPRODUCE_SEED, run_reproduce

            run_reproduce(out_dir=args.out, config=args.config,
                          seed=REPRODUCE_SEED if args.seed is None else args.seed)
        elif args.command == "uncertainty":
            from .uncertainty_sweep import run_uncertainty

            run_uncertainty(out_dir=args.out, config=args.config, seeds=args.seeds, workers=args.workers)
        elif args.command == "safety":
            from .safety_sweep import run_safety

            run_safety(draws=args.draws, root_seed=args.root_seed, out_dir=args.out, workers=args.workers)
        elif args.command == "eval":
            from .eval_sweep import run_eval

            if args.address is not None and args.backend != "ray":
                raise ValueError("--address needs --backend ray")
            try:
                run_eval(args.config, args.out, workers=args.workers, backend=args.backend, address=args.address)
            except ImportError as exc:  # the ray extra is missing
                raise ValueError(str(exc)) from None
        elif args.command == "train" and args.config.method == "cloning":
            try:
                from cavftc.training.behaviour_cloning import train_cloning
            except ImportError as exc:
                raise ValueError(f"needs the 'rl' extra (torch): {exc}") from None
            done = train_cloning(args.config, args.out)
            print(f"fitted on {done.samples:,} demonstrations in {done.seconds / 60:.1f} min (episodes with a "
                  f"collision per round: {list(done.crashed)}); policy: {done.policy}")
        elif args.command == "train":
            try:
                from cavftc.training.ppo_trainer import train
            except ImportError as exc:
                raise ValueError(f"needs the 'rl' extra (torch, stable-baselines3): {exc}") from None
            result = train(args.config, args.out, resume=args.resume)
            start = f"from the clone in {args.out / 'cloning'} " if args.config.ppo.init_policy == "cloning" else ""
            print(f"trained {start}on {result.samples:,} samples in {result.seconds / 60:.1f} min "
                  f"({100 * result.env_share:.0f} % in the environment, {100 * result.padded_share:.0f} % padding); "
                  f"best policy: {result.best}")
        elif args.command == "warmup":
            from .warmup import warm_caches

            seconds = warm_caches()
            print(f"numba kernels compiled and cached in {sum(seconds.values()):.1f} s")
        elif args.command == "bench":
            from .bench import run_bench

            run_bench(out=args.out, quick=args.quick, external=not args.skip_external, only=args.only)
    except (ValueError, OSError) as exc:  # bad input or an unusable path: say what was wrong, no traceback
        print(f"cavftc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:  # Ctrl-C: one line saying what is kept, the shell's status for SIGINT
        print(f"\ncavftc {args.command}: {_interrupted(args.command, exc)}", file=sys.stderr)
        return INTERRUPTED
    return 0


# the exit status after Ctrl-C (128 + SIGINT, as a shell reports it)
INTERRUPTED = 130


def _interrupted(command: str, exc: KeyboardInterrupt) -> str:
    """What a Ctrl-C of ``command`` leaves: the sweep's count of stored cells, else what a rerun does."""
    from .sweep_engine import SweepInterrupted

    if isinstance(exc, SweepInterrupted):
        return str(exc)
    if command == "train":
        return "interrupted; rerun with --resume to continue from the last checkpoint (cloning: rerun, its " \
               "finished rounds are reused)"
    return "interrupted; nothing was kept of the unfinished run, rerun it"


if __name__ == "__main__":
    sys.exit(main())
