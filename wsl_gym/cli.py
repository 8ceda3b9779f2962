"""The ``wsl-gym`` command: make and inspect scenarios, and run the demo."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

DEFAULT_SCENARIO_DIR = Path("scenarios")
OPTIONAL_MODULES = {"ray", "tensorboard"}
"""Modules of the extras whose absence a subcommand reports as a message (the hint)."""


class ExpectedError(RuntimeError):
    """Errors a subcommand reports as a message with exit code 2 (e.g. a missing cache)."""


def _cmd_make_scenario(args: argparse.Namespace) -> int:
    from wsl_gym.data.synthetic import get_preset, make_scenario

    overrides = {k: v for k, v in (("shift", args.shift), ("dwell_spread", args.dwell_spread))
                 if v is not None}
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
    import torch

    from wsl_gym._io import atomic_write_json, atomic_write_png
    from wsl_gym.data import load_scenario
    from wsl_gym.data.inspect import contact_sheet, format_stats, split_stats
    from wsl_gym.data.synthetic import make_scenario
    from wsl_gym.detector.figures import format_seed_figures, seed_figures
    from wsl_gym.features.cache import load_features, prepare_features

    torch.set_num_threads(args.jobs)
    out = Path(args.out)
    root = out / "scenarios" / args.preset
    start = time.perf_counter()
    make_scenario(args.preset, root, seed=args.seed, n_jobs=args.jobs)
    print(f"[1/5] scenario {args.preset!r} ready in {root} ({time.perf_counter() - start:.1f} s)")
    scenario = load_scenario(root)
    print(format_stats(scenario, split_stats(scenario)))
    sheet = out / f"sheet_{args.preset}.png"
    atomic_write_png(sheet, contact_sheet(scenario))
    print(f"[2/5] contact sheet written to {sheet}")
    start = time.perf_counter()
    prepare_features(scenario)
    feats = load_features(scenario)
    dim = feats["labeled"].roi_features.shape[-1]
    print(f"[3/5] features ready in {root / 'features'} ({time.perf_counter() - start:.1f} s; "
          f"{feats['labeled'].roi_features.shape[1]} proposals x {dim} dims per image)")
    start = time.perf_counter()
    figures = seed_figures(root, seeds=[0])
    atomic_write_json(out / f"seed_{args.preset}.json", figures)
    print(f"[4/5] seed and oracle detectors ({time.perf_counter() - start:.1f} s; figures in "
          f"{out / f'seed_{args.preset}.json'})")
    print(format_seed_figures(figures))
    from baselines.benchmark import run_benchmark, table1

    start = time.perf_counter()
    print(f"[5/5] short benchmark: 1 trial, budgets {DEMO_BUDGETS}, the first {DEMO_FRAMES} "
          f"stream frames, {len(DEMO_POLICIES)} policies (the full one: wsl-gym benchmark)")
    rows = run_benchmark([root], 1, DEMO_BUDGETS, out / "benchmark", jobs=args.jobs,
                         settings={"stream_range": (0, DEMO_FRAMES)}, policies=DEMO_POLICIES)
    print(table1(rows))
    print(f"{len(rows)} episodes in {time.perf_counter() - start:.0f} s; results, table1.md "
          f"and fig3_{args.preset}.png in {out / 'benchmark'}")
    return 0


DEMO_BUDGETS = [5, 10, 20]
DEMO_FRAMES = 300
DEMO_POLICIES = ["supervised", "ss-baseline", "ss-positives", "uniform-random", "k-means",
                 "coin-flip", "fixed-window", "adaptive-window"]
"""The demo's short benchmark: Table I's policies and the five AL ones on the stream's
first frames (a window drawn at random may hold no CIV-passing frame)."""


def _cmd_train_rpn(args: argparse.Namespace) -> int:
    import shlex

    import torch

    from wsl_gym.data import load_scenario
    from wsl_gym.data.synthetic import make_scenario
    from wsl_gym.features.extractor import ExtractorConfig, FeatureExtractor
    from wsl_gym.features.rpn import DEFAULT_RPN_WEIGHTS, save_rpn
    from wsl_gym.features.rpn_training import RPNTrainingConfig, proposal_recall, train_rpn

    out = args.out or DEFAULT_RPN_WEIGHTS
    torch.set_num_threads(args.threads)
    pretrain = load_scenario(make_scenario("pretrain", args.pretrain_dir, seed=args.seed))
    config = RPNTrainingConfig(epochs=args.epochs, seed=args.seed)
    extractor = FeatureExtractor(ExtractorConfig(), rpn_weights=None)
    start = time.perf_counter()
    head, history = train_rpn(extractor, pretrain.labeled, config=config)
    train_seconds = time.perf_counter() - start
    extractor.rpn = head
    recall = {"pretrain/val": proposal_recall(extractor, pretrain.val)}
    target = load_scenario(make_scenario("large-shift", args.eval_dir, seed=0))
    recall["large-shift/test"] = proposal_recall(extractor, target.test)
    record = {
        "command": "wsl-gym " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
        "seed": args.seed, "training": {**config.__dict__}, "train_seconds": train_seconds,
        "history": history, "recall": recall,
        "note": "trained on the synthetic pretraining classes only (preset 'pretrain', "
                "labeled split); recall is over non-difficult boxes",
    }
    save_rpn(head, out, record)
    for name, r in recall.items():
        print(f"{name}: recall@0.5 {r['recall@0.5']:.3f}  recall@0.7 {r['recall@0.7']:.3f}  "
              f"({r['boxes']} boxes, {r['proposals_per_image']:.0f} proposals/image)")
    print(f"RPN head written to {out} (+ .json record), trained in {train_seconds:.0f} s")
    return 0


def _cmd_prepare(args: argparse.Namespace) -> int:
    import torch

    from wsl_gym.data import load_scenario
    from wsl_gym.features.cache import load_features, prepare_features

    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario_dir)
    if args.maskrcnn_weights is not None:
        from wsl_gym.features.maskrcnn import MaskRCNNConfig, MaskRCNNExtractor

        extractor = MaskRCNNExtractor(MaskRCNNConfig(weights_path=str(args.maskrcnn_weights)),
                                      device=args.device)
    else:
        from wsl_gym.features.extractor import FeatureExtractor

        extractor = FeatureExtractor(device=args.device)
    start = time.perf_counter()
    root = prepare_features(scenario, extractor)
    seconds = time.perf_counter() - start
    start = time.perf_counter()
    feats = load_features(scenario, extractor.fingerprint())
    load_seconds = time.perf_counter() - start
    sizes = ", ".join(f"{s} {len(f)}" for s, f in feats.items())
    print(f"features of {scenario.name!r} ready in {root} ({sizes} frames; "
          f"prepared in {seconds:.1f} s, loaded in {load_seconds:.2f} s)")
    return 0


def _cmd_seed(args: argparse.Namespace) -> int:
    import torch

    from wsl_gym._io import atomic_write_json
    from wsl_gym.detector.figures import format_seed_figures, seed_figures
    from wsl_gym.features.cache import CacheError

    torch.set_num_threads(args.threads)
    try:
        figures = seed_figures(args.scenario_dir, seeds=args.seeds)
    except CacheError as error:
        raise ExpectedError(str(error)) from error
    print(format_seed_figures(figures))
    if args.json:
        atomic_write_json(args.json, figures)
        print(f"figures written to {args.json}")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from baselines.benchmark import check_policies, run_benchmark, table1
    from wsl_gym.envs.assets import resolve_scenario

    budgets = _budgets(args.budgets)
    policies = None if args.policies is None else [
        name.strip() for name in args.policies.split(",") if name.strip()]
    check_policies(policies)  # before a preset is rendered or a seed fitted
    scenario = resolve_scenario(args.scenario)
    start = time.perf_counter()
    rows = run_benchmark([scenario], args.trials, budgets, args.out, jobs=args.jobs,
                         settings=_benchmark_settings(args), policies=policies,
                         engine=args.engine, address=args.address)
    print(table1(rows))
    files = ", ".join(sorted(p.name for p in args.out.iterdir() if p.suffix in (".json", ".csv",
                                                                                 ".md", ".png")))
    print(f"{len(rows)} rows in {args.out} ({files}) [{time.perf_counter() - start:.0f} s]")
    return 0


ALGO_HELP = "ppo, a2c, dqn or maskable_ppo (default; sb3-contrib, uses the action masks)"


def _env_settings(args: argparse.Namespace) -> dict:
    budgets = _budgets(args.budget, "--budget")
    several = {"budgets": budgets} if len(budgets) > 1 else {}
    return {"window": args.window, "budget": max(budgets), **several,
            "pseudo_label": args.pseudo_label,
            "cross_validate": not (args.no_civ or args.query_only),
            "allow_pseudo_label": not args.query_only, "observation": args.observation,
            "label_cost": args.label_cost, **_rows_settings(args)}


def _rows_settings(args: argparse.Namespace) -> dict:
    """``--civ-rows-on-disk``, ``--civ-rows``, ``--civ-proposals`` and ``--seed-rows`` as
    env settings; each absent when not given, so records stay as before."""
    civ = {**({} if args.civ_rows is None else {"rows": args.civ_rows}),
           **({} if args.civ_proposals is None else {"proposals": args.civ_proposals})}
    return {**({"civ_rows_on_disk": True} if args.civ_rows_on_disk else {}),
            **({"civ": civ} if civ else {}),
            **({} if args.seed_rows is None else {"seed_rows": args.seed_rows})}


def _cmd_train(args: argparse.Namespace) -> int:
    import json

    from baselines.agents import TrainConfig, train

    hyper = json.loads(args.hyperparameters) if args.hyperparameters else {}
    config = TrainConfig(algo=args.algo, scenario=args.scenario, timesteps=args.timesteps,
                         seed=args.seed, n_envs=args.n_envs, env=_env_settings(args),
                         eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                         pace_shaping=args.pace_shaping, hyperparameters=hyper,
                         threads=args.threads, imitate=args.imitate,
                         imitate_episodes=args.imitate_episodes)
    record = train(config, args.out, resume=args.resume, tensorboard=args.tensorboard)
    last = record["evaluations"][-1]["mean_return"] if record["evaluations"] else float("nan")
    print(f"{args.algo}: {record['env_steps']} env steps in {record['train_seconds']:.0f} s; "
          f"last validation return {last:.2f}; model {args.out.with_suffix('.zip')}, "
          f"config {args.out.with_suffix('.json')}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from baselines.benchmark import check_policies, policy_name, run_benchmark, table1
    from wsl_gym.envs.assets import resolve_scenario

    budgets = _budgets(args.budgets)
    check_policies([str(args.policy)])  # before a preset is rendered or a seed fitted
    rows = run_benchmark([resolve_scenario(args.scenario)], args.trials, budgets, args.out,
                         jobs=args.jobs, settings=_benchmark_settings(args),
                         policies=[str(args.policy)], engine=args.engine,
                         address=args.address)
    print(table1(rows))
    name = policy_name(str(args.policy))
    print(f"{sum(r['policy'] == name for r in rows)} rows of {name} added to "
          f"{args.out / 'results.json'}")
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    import json

    from baselines.compare import compare_table
    from wsl_gym._io import atomic_write_bytes

    results = args.results / "results.json"
    if not results.exists():
        raise FileNotFoundError(f"no benchmark results at {results}")
    table = compare_table(json.loads(results.read_text())["rows"], _budgets(args.budgets),
                          args.models, args.heuristics, args.decimals, args.by_trial)
    if not table:
        raise ValueError(f"{results} holds no rows of a trained agent; run `wsl-gym "
                         f"evaluate` first")
    atomic_write_bytes(args.results / "agents.md", table.encode())
    print(table + f"written to {args.results / 'agents.md'}")
    return 0


def _cmd_curves(args: argparse.Namespace) -> int:
    from baselines.plots import plot_learning_curves

    heldout, heldout_name, references = None, None, {}
    if args.reference and args.heldout is None:
        raise ValueError("--reference draws a level on the held-out panel: give --heldout too")
    if args.every is not None and args.heldout is None:
        raise ValueError("--every thins the checkpoints played held out: give --heldout too")
    if args.heldout is not None:
        from baselines.agents import heldout_gains, heldout_reference_gains
        from baselines.benchmark import check_policies
        from baselines.evaluation import run_record
        from wsl_gym._progress import progress_bar
        from wsl_gym.envs.assets import resolve_scenario

        names = [n for n in (args.reference or "").split(",") if n]
        check_policies(names)  # unknown names refused before any episode
        budgets = {run_record(m).get("config", {}).get("env", {}).get("budget")
                   for m in args.models}
        if names and len(budgets) != 1:
            raise ValueError(f"--reference: the models trained at different budgets "
                             f"({sorted(map(str, budgets))}); draw them apart")
        scenario = resolve_scenario(args.heldout)
        heldout, heldout_name, seed_maps = {}, Path(str(args.heldout)).name, {}
        with progress_bar(len(args.models) + len(names),
                          desc="models on the held-out scenario", unit="model") as bar:
            for model in args.models:
                heldout[str(model)] = heldout_gains(model, scenario, args.trials, args.window,
                                                    seed_maps, args.every)
                bar.update()
            for name in names:
                (budget,) = budgets
                references[name] = heldout_reference_gains(name, scenario, args.trials,
                                                           args.window, budget, seed_maps)
                bar.update()
    seeds = plot_learning_curves(args.models, args.out, heldout, heldout_name, references)
    print(f"learning curves of {len(seeds)} agent(s) "
          f"({', '.join(f'{name}: {n} seed(s)' for name, n in sorted(seeds.items()))}) "
          f"written to {args.out}")
    return 0


def _cmd_zoo(args: argparse.Namespace) -> int:
    from wsl_gym import zoo

    if args.add:
        target = zoo.add(args.add, args.models)
        print(f"added {args.add} to the zoo ({target})")
    elif args.models:
        raise ValueError("--models goes with --add NAME")
    for name in zoo.names():
        print(zoo.describe(name))
    return 0


def _cmd_diagnose(args: argparse.Namespace) -> int:
    import json

    from baselines.diagnostics import coverage_table, errors_table
    from wsl_gym._io import atomic_write_bytes
    from wsl_gym.data import load_scenario
    from wsl_gym.envs.assets import resolve_scenario
    from wsl_gym.features import load_features

    results = args.results / "results.json"
    if not results.exists():
        raise FileNotFoundError(f"no benchmark results at {results}")
    rows = json.loads(results.read_text())["rows"]
    scenarios = {}
    for name in args.scenario:
        scenario = load_scenario(resolve_scenario(name))
        scenarios[scenario.root.name] = (scenario, load_features(scenario)["stream"].image_features)
    text = ("# Diagnostics\n\nTop test detections by kind and pseudo-label quality:\n\n"
            + (errors_table(rows) or "(no rows with test_errors)\n")
            + "\nWhat the queried frames cover:\n\n" + coverage_table(rows, scenarios))
    atomic_write_bytes(args.results / "diagnostics.md", text.encode())
    print(text + f"written to {args.results / 'diagnostics.md'}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from baselines.sweep import sweep

    results = sweep(args.algo, args.scenario, args.timesteps, args.samples, args.out,
                    seeds=args.seeds, env=_env_settings(args), address=args.address)
    shown = set()
    for r in results:  # best set first, one line per set
        if r["set"] in shown:
            continue
        shown.add(r["set"])
        returns = [f"{x['validation_return']:.2f}" for x in results if x["set"] == r["set"]]
        hyper = ", ".join(f"{k} {v:.3g}" for k, v in r["hyperparameters"].items())
        print(f"set {r['set']} ({hyper}): validation return {r['set_mean_return']:.2f} "
              f"mean over seeds ({', '.join(returns)})")
    return 0


def _positive_int(text: str) -> int:
    """An argparse type: an int >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (found {value})")
    return value


def _budgets(text: str, option: str = "--budgets") -> list[int]:
    try:
        budgets = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        budgets = []
    if not budgets or min(budgets) < 0:
        raise ValueError(f"{option} must be comma-separated integers >= 0 (found {text!r})")
    return budgets


def _add_window_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--window", type=int, default=None,
                   help="frames per episode, its start drawn by the trial seed (default: the "
                   "whole stream)")


def _add_rows_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--civ-rows-on-disk", action="store_true",
                   help="keep CIV's stitched images' kernel rows on disk (same results; later "
                   "episodes of a detector seed read them instead of computing them; ~1.5 MB "
                   "an image)")
    p.add_argument("--civ-rows", default=None, choices=["float32", "int16"],
                   help="how CIV stores its kernel rows: float32 (exact, the default) or "
                   "int16 (an approximation: half the bytes; docs/civ.md)")
    p.add_argument("--civ-proposals", type=_positive_int, default=None, metavar="N",
                   help="CIV scores the first N RoIs of a stitched image by objectness (an "
                   "approximation: N/300 of the bytes, so a bounded cache holds 300/N times "
                   "the images; default: all, exact; docs/civ.md)")
    p.add_argument("--seed-rows", default=None, choices=["float32", "int16"],
                   help="how the seed's kernel rows of the stream, val and test splits are "
                   "kept: int16 (the default: one scale per row, 60%% of float32's bytes) "
                   "or float32 (docs/caches.md)")


def _add_engine_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--engine", default="process",
                   help="where the episodes run: process (a pool of --jobs processes here, "
                   "the default) or ray (--jobs Ray actors; extra [distributed])")
    p.add_argument("--address", default=None,
                   help="with --engine ray: the Ray cluster to join (auto: this node's, or "
                   "ray://host:10001; default: a local Ray)")


def _benchmark_settings(args: argparse.Namespace) -> dict:
    """The env settings of ``--window`` (none for the whole stream) and the rows flags
    (:func:`_rows_settings`)."""
    return {**({} if args.window is None else {"window": args.window}),
            **_rows_settings(args)}


def _add_env_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--window", type=int, default=300, help="frames per training episode")
    p.add_argument("--budget", default="10",
                   help="queries per training episode, or several comma-separated (each "
                   "episode draws one; held-out curves play the largest; pair with "
                   "--observation v2, which shows the agent its budget)")
    p.add_argument("--pseudo-label", default="positives", choices=["positives", "all"],
                   help="what the pseudo-label action adds (default positives)")
    p.add_argument("--no-civ", action="store_true",
                   help="no CIV in the observation (faster; pseudo-labels then go unchecked)")
    p.add_argument("--query-only", action="store_true",
                   help="an AL agent: no pseudo-label action (masked) and no CIV")
    p.add_argument("--observation", default="v0", choices=["v0", "v1", "v2"],
                   help="the env's observation: v0 (11 entries), v1 (18: with class "
                   "coverage, novelty and pace; the -v1 ids) or v2 (20: v1's and the "
                   "budget's size; the -v2 ids)")
    p.add_argument("--label-cost", type=float, default=0.1,
                   help="reward charged per query, in val mAP points (default 0.1; 0: the "
                   "benchmark's own objective, test mAP at a budget, whatever it costs)")
    _add_rows_arguments(p)


def _cache_scenarios(args: argparse.Namespace) -> list[Path]:
    """The scenario folders ``wsl-gym cache`` covers: those named by ``--scenario`` (folders,
    or preset names rendered under the home; repeatable or comma-separated), else every
    one under the home."""
    from wsl_gym.envs.assets import home

    presets = home() / "scenarios"
    named = [name for value in args.scenario or [] for name in value.split(",") if name]
    if not named:
        return sorted(p for p in presets.iterdir() if p.is_dir()) if presets.is_dir() else []
    folders = []
    for name in named:
        folder = next((f for f in (Path(name), presets / name) if f.is_dir()), None)
        if folder is None:
            raise ExpectedError(f"scenario {name!r} is neither a folder nor rendered in "
                                f"{presets}")
        folders.append(folder)
    return folders


def _cache_rows(entries: list) -> list[tuple[int, str, float]]:
    """(bytes, what, last used) of each of ``entries`` (:class:`wsl_gym.cache.CacheEntry`),
    the CIV stitched images' files as one; the most recently used first, the kept last."""
    images = [e for e in entries if e.kind == "civ-images"]
    rows = [(e.size, e.describe(), e.last_used, e.regenerable)
            for e in entries if e.kind != "civ-images"]
    if images:
        rows.append((sum(e.size for e in images), f"CIV stitched images ({len(images):,} "
                     f"file{'s' * (len(images) != 1)})", max(e.last_used for e in images), True))
    return [row[:3] for row in sorted(rows, key=lambda row: (not row[3], -row[2]))]


def _cmd_cache_list(args: argparse.Namespace) -> int:
    from datetime import datetime

    from wsl_gym.cache import cache_budget, format_size, scan

    def line(size: int, what: str, used: float) -> str:
        when = datetime.fromtimestamp(used).strftime("%Y-%m-%d %H:%M") if used else "-"
        return f"  {format_size(size):>9}  {what:<60} last used {when}"

    scenarios = _cache_scenarios(args)
    total = regenerable = 0
    for scenario in scenarios:
        entries = scan(scenario)
        print(scenario)
        for row in _cache_rows(entries):
            print(line(*row))
        held = sum(e.size for e in entries)
        ours = sum(e.size for e in entries if e.regenerable)
        print(f"  total {format_size(held)}, of which {format_size(ours)} regenerable "
              f"(bound WSL_GYM_CACHE_GB: {format_size(cache_budget())})")
        total, regenerable = total + held, regenerable + ours
    print(f"overall {format_size(total)}, of which {format_size(regenerable)} regenerable, "
          f"in {len(scenarios)} scenario{'s' * (len(scenarios) != 1)}")
    return 0


def _cmd_cache_clear(args: argparse.Namespace) -> int:
    from wsl_gym.cache import clear, format_size

    if not (args.seeds or args.civ or args.all):
        raise ExpectedError("nothing selected to clear: pass --seeds KEY ... (a seed's key or "
                            "its start, as `wsl-gym cache list` shows), --civ, or --all")
    freed, names, kept = 0, [], []
    for scenario in _cache_scenarios(args):
        deleted, busy = clear(scenario, seeds=args.seeds, civ=args.civ, everything=args.all)
        freed += sum(e.size for e in deleted)
        names += [f"{scenario.name}: {what} ({format_size(size)})"
                  for size, what, _ in _cache_rows(deleted)]
        kept += [f"{scenario.name}: {e.describe()}: in use by a running process, kept"
                 for e in busy]
    print(f"freed {format_size(freed)}" + (": " + "; ".join(names) if names else ""))
    for note in kept:
        print(note)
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
    p.add_argument(
        "--dwell-spread",
        type=float,
        default=None,
        help="σ >= 0: the stream's table-top layouts are filmed for unequal lengths "
        "(shares exp(σ·z) of the same total; default 0, equal)",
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
        "train-rpn",
        help="train the class-agnostic RPN on pretraining classes",
        description="Train the RPN head on the 'pretrain' preset (classes disjoint from the "
        "targets) and report proposal recall on its val split and on the large-shift test split.",
    )
    p.add_argument("--pretrain-dir", type=Path, default=DEFAULT_SCENARIO_DIR / "pretrain")
    p.add_argument("--eval-dir", type=Path, default=DEFAULT_SCENARIO_DIR / "large-shift")
    p.add_argument("--epochs", type=int, default=10, help="training epochs (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenes and the training")
    p.add_argument("--threads", type=int, default=jobs_default, help="torch threads")
    p.add_argument("--out", type=Path, default=None,
                   help="weights file (default: the one shipped in the package)")
    p.set_defaults(func=_cmd_train_rpn)

    p = sub.add_parser(
        "prepare",
        help="compute the feature cache of a scenario",
        description="Extract proposals and RoI features of every frame of the four splits "
        "into SCENARIO_DIR/features (resumable; recomputed when images, config or weights "
        "change).",
    )
    p.add_argument("scenario_dir", type=Path, help="scenario directory (VOC layout)")
    p.add_argument("--threads", type=int, default=jobs_default, help="torch threads")
    p.add_argument("--maskrcnn-weights", type=Path, default=None,
                   help="use torchvision's Mask R-CNN R50-FPN with this COCO state-dict file "
                   "instead of the default extractor (needs the [maskrcnn] extra)")
    p.add_argument("--device", default="cpu",
                   help="where the extractor runs: cpu (default) or cuda")
    p.set_defaults(func=_cmd_prepare)

    p = sub.add_parser(
        "seed",
        help="train the seed model, print seed and oracle test mAP",
        description="Fit the seed detector on the labeled split (for each seed), print its "
        "test mAP, the oracle's (seed + every stream frame with its ground truth) and the "
        "stream objects the seed misses at score 0.5; mean and std over the seeds.",
    )
    p.add_argument("scenario_dir", type=Path, help="scenario directory with prepared features")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                   help="detector seeds (centres, Minibootstrap order); default 0 1 2")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--threads", type=int, default=jobs_default, help="torch threads")
    p.set_defaults(func=_cmd_seed)

    p = sub.add_parser(
        "benchmark",
        help="run the paper's policies x budgets x trials, write tables and plots",
        description="Evaluate every paper policy (Supervised, SS baseline, SS positives-only, "
        "the five AL policies and each AL + SS positives-only) at each budget for each trial "
        "on a scenario; write results.json/.csv, table1.md and the figures into --out (rows "
        "of other scenarios already there are kept).",
    )
    p.add_argument("--scenario", default="large-shift", help="preset name or scenario dir")
    p.add_argument("--trials", type=int, default=3, help="trials (episode and policy seeds)")
    p.add_argument("--budgets", default="5,10,20,40,80", help="comma-separated budgets")
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    p.add_argument("--jobs", type=int, default=jobs_default, help="worker processes")
    p.add_argument("--policies", default=None,
                   help="comma-separated policies (default: every paper policy): paper "
                   "policy names, trained models (.zip, zoo:NAME), policies of installed "
                   "packages (entry points of group wsl_gym.policies, by name) or import "
                   "paths module:attr of a Policy class or factory (given seed=TRIAL when "
                   "it takes a seed, else TRIAL when it takes one argument)")
    _add_window_argument(p)
    _add_rows_arguments(p)
    _add_engine_arguments(p)
    p.set_defaults(func=_cmd_benchmark)

    p = sub.add_parser(
        "train",
        help="train an SB3 selection policy on a scenario's training streams",
        description="Train PPO, A2C, DQN or MaskablePPO on windows of the first two thirds "
        "of the scenario's stream, evaluating on windows of the last third; write "
        "OUT.zip (the model), OUT.json (the run) and OUT_checkpoints/ (a checkpoint every "
        "10,000 env steps, from which --resume goes on with a stopped run).",
    )
    p.add_argument("--algo", default="maskable_ppo", help=ALGO_HELP)
    p.add_argument("--scenario", default="large-shift",
                   help="preset name or scenario dir; several, comma-separated, train on "
                   "each world in turn (env k on world k mod W)")
    p.add_argument("--timesteps", type=int, default=20_000, help="env steps in all")
    p.add_argument("--seed", type=int, default=0, help="agent and env seed")
    p.add_argument("--out", type=Path, required=True, help="model path without .zip")
    p.add_argument("--n-envs", type=int, default=jobs_default, help="parallel envs")
    p.add_argument("--eval-every", type=int, default=5_000, help="env steps between evaluations")
    p.add_argument("--eval-episodes", type=int, default=2, help="validation episodes")
    p.add_argument("--hyperparameters", default=None,
                   help='JSON of algorithm keyword arguments, e.g. \'{"n_steps": 256}\'')
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads per env (default: cores / n-envs)")
    p.add_argument("--pace-shaping", type=float, default=0.0,
                   help="weight of the pacing reward shaping on the training envs (0: none; "
                   "the episode return is unchanged, wsl_gym.envs.PacingShaping)")
    p.add_argument("--imitate", default=None, metavar="POLICY",
                   help="first clone the actor-critic to this paper policy's training "
                   "episodes (e.g. adaptive-window; baselines.imitation), then train")
    p.add_argument("--imitate-episodes", type=int, default=40,
                   help="training episodes of --imitate's policy to clone")
    p.add_argument("--resume", action="store_true",
                   help="go on with OUT's run from its last checkpoint (the same settings; "
                   "--timesteps may grow); nothing to resume: train from the start; trained "
                   "to --timesteps already: do nothing")
    p.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                   help="also write SB3's TensorBoard logs into DIR/<OUT's name>_<run> "
                   "(rollout/ep_rew_mean, train/ losses, eval/, and env/map_val, "
                   "env/queries_used, env/pseudo_labeled at episode ends; --resume goes on "
                   "in the latest run's folder); needs the tensorboard extra: pip install "
                   "'wsl-gym[tensorboard]'")
    _add_env_arguments(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser(
        "evaluate",
        help="evaluate a trained model like the paper's policies, add it to the benchmark",
        description="Run a trained model (.zip) through the benchmark's evaluation loop on "
        "whole streams (or --window frames) of a scenario (held-out when it was trained "
        "elsewhere) for each budget and trial; add its rows to --out's results and redraw "
        "Table I and Fig. 3.",
    )
    p.add_argument("--policy", required=True,
                   help="the model's .zip, or zoo:NAME for a model of the zoo (wsl-gym zoo)")
    p.add_argument("--scenario", default="large-shift", help="preset name or scenario dir")
    p.add_argument("--trials", type=int, default=5, help="trials (detector and episode seeds)")
    p.add_argument("--budgets", default="10,40", help="comma-separated budgets")
    p.add_argument("--out", type=Path, default=Path("results"), help="benchmark folder")
    p.add_argument("--jobs", type=int, default=jobs_default, help="worker processes")
    _add_window_argument(p)
    _add_rows_arguments(p)
    _add_engine_arguments(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser(
        "compare",
        help="learned agents against the best heuristics, mean ± 95%% CI per budget",
        description="From a benchmark folder's results.json, write agents.md: per scenario "
        "with trained-agent rows, the best AL heuristics (and the best stream-based one) and "
        "each learned agent (models named NAME_s<seed> pooled as seeds of one agent), test "
        "mAP mean ± 95% CI per budget, training time and env steps per seed.",
    )
    p.add_argument("--results", type=Path, default=Path("results"), help="benchmark folder")
    p.add_argument("--models", type=Path, nargs="*", default=[],
                   help="the agents' .zip files (their .json run records give the costs)")
    p.add_argument("--budgets", default="10,40", help="comma-separated budgets")
    p.add_argument("--heuristics", type=int, default=3, help="best heuristics listed")
    p.add_argument("--decimals", type=int, default=1, choices=range(7), metavar="N",
                   help="digits after the point of the means and intervals (0-6)")
    p.add_argument("--by-trial", action="store_true",
                   help="paired differences averaged over seeds per trial, the interval over "
                   "trials only (wider)")
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser(
        "curves",
        help="learning curves of trained agents: validation return vs env steps (PNG)",
        description="From trained models' run records (.json beside each .zip), draw the "
        "validation return against env steps; models named NAME_s<seed> are seeds of one "
        "agent (mean, band from the lowest to the highest seed). With --heldout, a second "
        "panel: each checkpoint's held-out test mAP gain over the seed, mean over trials.",
    )
    p.add_argument("--models", type=Path, nargs="+", required=True, help="the models' .zip")
    p.add_argument("--out", type=Path, default=Path("learning_curves.png"), help="PNG path")
    p.add_argument("--heldout", default=None, metavar="SCENARIO",
                   help="also play every checkpoint on this held-out scenario (preset name or "
                   "dir) at its training budget and draw its test mAP gain over the seed")
    p.add_argument("--trials", type=int, default=3, help="with --heldout: trials per checkpoint")
    p.add_argument("--reference", default=None, metavar="POLICIES",
                   help="with --heldout: comma-separated heuristics (benchmark policy names, "
                   "e.g. adaptive-window,adaptive-window+ss-positives) played on the same "
                   "trials at the models' training budget, each drawn as a level line")
    p.add_argument("--every", type=_positive_int, default=None, metavar="STEPS",
                   help="with --heldout: play only the first checkpoint at or past each "
                   "multiple of STEPS env steps, and the final model (fewer episodes where "
                   "each is slow, e.g. with CIV; default: every checkpoint)")
    _add_window_argument(p)
    p.set_defaults(func=_cmd_curves)

    p = sub.add_parser(
        "diagnose",
        help="why the policies score what they score (hidden ground truth, after the fact)",
        description="From a benchmark folder's results.json, write diagnostics.md: per "
        "policy the kinds of the final model's top test detections (correct, localisation, "
        "confusion, background), its pseudo-labels' precision and recall and its "
        "pseudo-label actions (how many, where in the window; a learned agent's seeds "
        "pooled); per AL policy "
        "and budget what the queried frames cover (classes, sequences, k-centre cost of the "
        "image features) on each --scenario.",
    )
    p.add_argument("--results", type=Path, default=Path("results"), help="benchmark folder")
    p.add_argument("--scenario", nargs="+", default=["large-shift"],
                   help="the scenarios (preset names or dirs) of the rows to cover")
    p.set_defaults(func=_cmd_diagnose)

    p = sub.add_parser(
        "sweep",
        help="hyper-parameter sweep of a training run on Ray Tune (extra [distributed])",
        description="Sample SAMPLES hyper-parameter sets (learning rate, entropy bonus, "
        "discount) x SEEDS and train each as one Ray Tune trial (a process); rank them by "
        "validation return. Local by default; --address joins an existing Ray cluster.",
    )
    p.add_argument("--algo", default="maskable_ppo", help=ALGO_HELP)
    p.add_argument("--scenario", default="large-shift", help="preset name or scenario dir")
    p.add_argument("--timesteps", type=int, default=20_000, help="env steps per trial")
    p.add_argument("--samples", type=int, default=4, help="hyper-parameter sets")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds")
    p.add_argument("--out", type=Path, default=Path("models/sweep"), help="output folder")
    p.add_argument("--address", default=None, help="Ray cluster address (default: local)")
    _add_env_arguments(p)
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser(
        "zoo",
        help="list the trained selection policies shipped in the package (zoo:NAME)",
        description="List the model zoo, one model per line, its name first (run one with "
        "`wsl-gym evaluate --policy zoo:NAME`). --add NAME --models M_s*.zip copies into the "
        "zoo, as NAME, the seed with the best validation return (mean of its last 5 "
        "evaluations), with its run record.",
    )
    p.add_argument("--add", metavar="NAME", default=None, help="add a model under this name")
    p.add_argument("--models", type=Path, nargs="*", default=[],
                   help="with --add: the seeds' .zip files to pick from")
    p.set_defaults(func=_cmd_zoo)

    p = sub.add_parser(
        "cache",
        help="list or clear the regenerable caches of the scenarios (seeds, CIV)",
        description="`list`: every cache of each scenario (under $WSL_GYM_HOME/scenarios, "
        "or --scenario), its size, what it is and when it was last used. `clear`: delete "
        "the caches named (--seeds KEY ..., --civ, --all); a cache a running process uses "
        "is kept. The scenario and its prepared features are never deleted. A run keeps "
        "each scenario's caches within WSL_GYM_CACHE_GB (10) GB, least recently used out.",
    )
    cache = p.add_subparsers(dest="cache_command", required=True, metavar="ACTION")
    for action, func in (("list", _cmd_cache_list), ("clear", _cmd_cache_clear)):
        q = cache.add_parser(action, help=f"{action} the caches")
        q.add_argument("--scenario", action="append", metavar="S",
                       help="preset name or scenario folder (repeatable or comma-separated; "
                       "default: every one under $WSL_GYM_HOME/scenarios)")
        q.set_defaults(func=func)
    q.add_argument("--seeds", nargs="+", default=[], metavar="KEY",
                   help="the seeds to delete (their keys, or the keys' starts)")
    q.add_argument("--civ", action="store_true", help="everything CIV cached")
    q.add_argument("--all", action="store_true",
                   help="every regenerable cache (never the scenario or its features)")

    p = sub.add_parser(
        "demo",
        help="the main job on the built-in synthetic scenario",
        description="Make the default scenario (cached), draw its contact "
        "sheet, print its statistics, prepare its feature cache, fit the seed detector, "
        "print its seed and oracle test mAP, and run a short benchmark (1 trial, budgets "
        "5/10/20, the first 300 stream frames) that prints Table I.",
    )
    p.add_argument("--preset", default="large-shift", help="scenario preset (default large-shift)")
    p.add_argument("--seed", type=int, default=0, help="rendering seed")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    p.add_argument("--jobs", type=int, default=jobs_default, help="worker processes")
    p.set_defaults(func=_cmd_demo)
    return parser


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so that flushing it at exit raises no second
    BrokenPipeError (the way Python's documentation gives for SIGPIPE)."""
    try:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    except (AttributeError, OSError, ValueError):  # not a file (a test's capture)
        pass


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``wsl-gym`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader left (`wsl-gym cache list | head`): stop quietly
        _silence_stdout()
        return 141  # 128 + SIGPIPE, as a shell reports it
    except (ValueError, OSError, ExpectedError, ImportError) as error:
        if isinstance(error, ImportError) and error.name not in OPTIONAL_MODULES:
            raise  # a bug, not a missing extra
        print(f"wsl-gym {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
