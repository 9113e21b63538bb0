"""The ``cavftc`` command line: ``cavftc run``, ``reproduce``, ``uncertainty``, ``bench``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cavftc", description="Collaborative fault-tolerant control of CAVs "
                                "at a non-signalized intersection.")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the paper's example (Sec. VI) and save a summary and pictures")
    run.add_argument("--config", type=Path, default=None, help="YAML config (default: the paper's example)")
    run.add_argument("--seed", type=int, default=0, help="scenario seed (default 0)")
    run.add_argument("--out", type=Path, default=Path("out/run"), help="output folder (default out/run)")
    run.add_argument("--gif", action="store_true", help="also save the episode as an animated GIF")

    rep = sub.add_parser("reproduce", help="the paper's example with and without FTC: figures 5-8 and a summary")
    rep.add_argument("--out", type=Path, default=Path("out/reproduce"), help="output folder (default out/reproduce)")
    rep.add_argument("--config", type=Path, default=None, help="YAML config (default configs/reproduce.yaml)")
    rep.add_argument("--seed", type=int, default=None, help="scenario seed (default 688)")

    unc = sub.add_parser("uncertainty", help="diagnosis and FTC safety against V2V packet drops and delays")
    unc.add_argument("--out", type=Path, default=Path("out/uncertainty"),
                     help="output folder; runs already in it are reused (default out/uncertainty)")
    unc.add_argument("--config", type=Path, default=None, help="YAML config (default configs/uncertainty.yaml)")
    unc.add_argument("--seeds", type=int, default=5, help="noise and channel draws per point (default 5)")

    bench = sub.add_parser("bench", help="measure simulator speed and compare with other simulators")
    bench.add_argument("--out", type=Path, default=Path("out/bench.json"), help="JSON output (default out/bench.json)")
    bench.add_argument("--quick", action="store_true", help="shorter measurements (for tests)")
    bench.add_argument("--skip-external", action="store_true", help="do not measure highway-env and SUMO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "run":
            from .run_example import run_example

            run_example(config=args.config, seed=args.seed, out_dir=args.out, gif=args.gif)
        elif args.command == "reproduce":
            from .reproduce import REPRODUCE_SEED, run_reproduce

            run_reproduce(out_dir=args.out, config=args.config,
                          seed=REPRODUCE_SEED if args.seed is None else args.seed)
        elif args.command == "uncertainty":
            from .uncertainty_sweep import run_uncertainty

            run_uncertainty(out_dir=args.out, config=args.config, seeds=args.seeds)
        elif args.command == "bench":
            from .bench import run_bench

            run_bench(out=args.out, quick=args.quick, external=not args.skip_external)
    except ValueError as exc:  # bad input: say what was wrong, no traceback
        print(f"cavftc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
