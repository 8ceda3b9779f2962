"""The ``wsl-gym`` command: make and inspect scenarios, and run the demo."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEFAULT_SCENARIO_DIR = Path("scenarios")


def _cmd_make_scenario(args: argparse.Namespace) -> int:
    from wsl_gym.data.synthetic import get_preset, make_scenario

    overrides = {} if args.shift is None else {"shift": args.shift}
    config = get_preset(args.preset, **overrides)
    start = time.perf_counter()
    root = make_scenario(config, args.out, seed=args.seed, n_jobs=args.jobs, force=args.force)
    print(
        f"scenario {config.name!r} (seed {args.seed}) in {root} "
        f"[{time.perf_counter() - start:.1f} s]"
    )
    return 0


def _cmd_show_scenario(args: argparse.Namespace) -> int:
    from wsl_gym._io import atomic_write_png
    from wsl_gym.data import load_scenario
    from wsl_gym.data.inspect import contact_sheet, format_stats, split_stats

    scenario = load_scenario(args.scenario_dir)
    print(format_stats(scenario, split_stats(scenario)))
    if args.out:
        atomic_write_png(args.out, contact_sheet(scenario, per_split=args.per_split))
        print(f"contact sheet written to {args.out}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from wsl_gym._io import atomic_write_png
    from wsl_gym.data import load_scenario
    from wsl_gym.data.inspect import contact_sheet, format_stats, split_stats
    from wsl_gym.data.synthetic import make_scenario

    out = Path(args.out)
    root = out / "scenarios" / args.preset
    start = time.perf_counter()
    make_scenario(args.preset, root, seed=args.seed, n_jobs=args.jobs)
    print(f"[1/2] scenario {args.preset!r} ready in {root} ({time.perf_counter() - start:.1f} s)")
    scenario = load_scenario(root)
    print(format_stats(scenario, split_stats(scenario)))
    sheet = out / f"sheet_{args.preset}.png"
    atomic_write_png(sheet, contact_sheet(scenario))
    print(f"[2/2] contact sheet written to {sheet}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``wsl-gym`` command, one subcommand per job."""
    parser = argparse.ArgumentParser(
        prog="wsl-gym",
        description="Weakly-supervised on-line detection as a Gymnasium environment.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    jobs_default = max(1, min(2, os.cpu_count() or 1))

    p = sub.add_parser(
        "make-scenario",
        help="render a synthetic scenario preset to disk",
        description="Render a synthetic preset (tiny, large-shift, small-shift, "
        "pretrain) into DIR in the VOC layout; skipped when DIR "
        "already holds the same intact scenario.",
    )
    p.add_argument("preset", help="preset name: tiny, large-shift, small-shift or pretrain")
    p.add_argument("--out", required=True, type=Path, help="output scenario directory")
    p.add_argument("--seed", type=int, default=0, help="rendering seed (default 0)")
    p.add_argument(
        "--shift",
        type=float,
        default=None,
        help="domain shift in [0, 1] of the table-top splits (default: the preset's)",
    )
    p.add_argument("--jobs", type=int, default=jobs_default, help="worker processes")
    p.add_argument("--force", action="store_true", help="re-render even if intact")
    p.set_defaults(func=_cmd_make_scenario)

    p = sub.add_parser(
        "show-scenario",
        help="print split statistics, write a contact sheet",
        description="Print per-split counts (images, boxes per class, mean box "
        "size) of a scenario and optionally write a contact sheet.",
    )
    p.add_argument("scenario_dir", type=Path, help="scenario directory (VOC layout)")
    p.add_argument("--out", type=Path, default=None, help="contact sheet PNG to write")
    p.add_argument("--per-split", type=int, default=6, help="frames per split on the sheet")
    p.set_defaults(func=_cmd_show_scenario)

    p = sub.add_parser(
        "demo",
        help="the main job on the built-in synthetic scenario",
        description="Make the default scenario (cached), draw its contact "
        "sheet and print its statistics.",
    )
    p.add_argument("--preset", default="large-shift", help="scenario preset (default large-shift)")
    p.add_argument("--seed", type=int, default=0, help="rendering seed")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    p.add_argument("--jobs", type=int, default=jobs_default, help="worker processes")
    p.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``wsl-gym`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as error:
        print(f"wsl-gym {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
