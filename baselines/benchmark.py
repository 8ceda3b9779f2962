"""The paper's benchmark: every policy x budget x trial on a scenario, tables and plots.

``run_benchmark`` evaluates the policies of :func:`paper_policies` (budget-free ones once
per trial) with :func:`baselines.evaluation.run_episode`, in parallel over processes, and
writes ``results.json``, ``results.csv``, ``table1.md`` and the figures
(:mod:`baselines.plots`) into ``out``. A policy may also be a trained model (the path of
its SB3 ``.zip``, see :mod:`baselines.agents`), whose rows are named ``<algo>:<model>``, or
a policy of your own (:func:`policy_factory`: an import path ``module:attr`` or an entry
point of :data:`ENTRY_POINT_GROUP`), whose rows are named as it was given; both join the
rows of the paper's policies. Every policy is checked before any work. Trial ``t`` fits
its seed model with detector seed ``t`` (Nyström centres, Minibootstrap order: the paper's
trials), resets its episodes with seed ``t`` and seeds its policies with ``t``, so a rerun
gives the same numbers. Jobs run
in trial order and each worker keeps one env (its feature banks are large). The workers are
processes of a pool on this machine (engine ``"process"``) or Ray actors, one process each,
on a local Ray or a cluster (engine ``"ray"``, the ``[distributed]`` extra); only the
executor differs, so both write the same rows and resume the same way.
"""

from __future__ import annotations

import csv
import importlib
import inspect
import io
import json
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from importlib import metadata
from pathlib import Path

import numpy as np

from baselines.evaluation import model_algo, run_episode, run_record
from baselines.policies import (
    AdaptiveWindow,
    CoinFlip,
    Combined,
    FixedWindow,
    KMeans,
    Policy,
    SSBaseline,
    SSPositives,
    Supervised,
    UniformRandom,
)
from wsl_gym import zoo
from wsl_gym._fork import forkserver_context, main_not_reimported
from wsl_gym._io import atomic_write_bytes, atomic_write_json
from wsl_gym._progress import progress_bar
from wsl_gym.envs.assets import seed_cache_budget, seed_cache_bytes

__all__ = ["AL_POLICIES", "ENGINES", "ENTRY_POINT_GROUP", "check_policies",
           "entry_point_policies", "make_policy", "paper_policies", "policy_factory",
           "run_benchmark", "table1"]

ENGINES = ("process", "ray")
"""Where the episodes run: a process pool on this machine, or Ray actors."""

RAY_READY_SECONDS = 120.0
"""How long the Ray workers may take to be placed and started before the run gives up."""

AL_POLICIES: dict[str, Callable[[int], Policy]] = {
    "uniform-random": lambda t: UniformRandom(seed=t),
    "k-means": lambda t: KMeans(seed=t),
    "coin-flip": lambda t: CoinFlip(seed=t),
    "fixed-window": lambda t: FixedWindow(delta=6),
    "adaptive-window": lambda t: AdaptiveWindow(alpha=0.5),
}
"""The five AL policies of Fig. 3 (pool-based first), by name, built for trial ``t``."""

BUDGET_FREE: dict[str, Callable[[int], Policy]] = {
    "supervised": lambda t: Supervised(),
    "ss-baseline": lambda t: SSBaseline(),
    "ss-positives": lambda t: SSPositives(),
}


def paper_policies() -> dict[str, tuple[Callable[[int], Policy], bool]]:
    """Every policy of the benchmark: name -> (factory of trial, uses a budget)."""
    out = {name: (make, False) for name, make in BUDGET_FREE.items()}
    out.update({name: (make, True) for name, make in AL_POLICIES.items()})
    for name, make in AL_POLICIES.items():
        out[f"{name}+ss-positives"] = (
            lambda t, make=make: Combined(make(t), SSPositives()), True)
    return out


ENTRY_POINT_GROUP = "wsl_gym.policies"
"""The entry-point group where installed packages register policies: the entry point's
name is the policy's name in ``--policies``, its object a policy class or factory
(:func:`policy_factory`). In a package's pyproject.toml::

    [project.entry-points."wsl_gym.policies"]
    every-kth = "my_package.policies:EveryKth"
"""


def entry_point_policies() -> dict[str, metadata.EntryPoint]:
    """The policies of :data:`ENTRY_POINT_GROUP`, by name (the first of equal names)."""
    found: dict[str, metadata.EntryPoint] = {}
    for entry in metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(entry.name, entry)
    return found


def policy_factory(name: str) -> Callable[[int], Policy]:
    """The factory of trial of the policy ``name`` (not a trained model): a paper policy
    (:func:`paper_policies`), else the entry point ``name`` of :data:`ENTRY_POINT_GROUP`,
    else the import path ``module:attr`` (``attr`` may be dotted). An entry point's or
    import path's object is a policy class or a factory of one, called for trial ``t``
    with ``seed=t`` when it takes a ``seed`` argument, else with ``t`` when it takes one
    required argument, else with none. Worker processes resolve ``name`` again, so it
    must import there too (the pool's workers get this process's ``sys.path``)."""
    paper = paper_policies()
    if name in paper:
        return paper[name][0]
    installed = entry_point_policies()
    if name in installed:
        try:
            make = installed[name].load()
        except Exception as error:  # whatever the package's import raises
            raise ValueError(f"--policies {name!r}: entry point {installed[name].value!r} of "
                             f"{ENTRY_POINT_GROUP} cannot be loaded ({error})") from error
    elif ":" in name:
        make = _imported(name)
    else:
        raise ValueError(f"unknown policies {[name]}; known: {sorted(paper)}, the entry "
                         f"points of {ENTRY_POINT_GROUP} ({sorted(installed) or 'none'}), "
                         f"an import path module:attr of a Policy class or factory, or the "
                         f"path of a trained model (.zip)")
    return _trial_factory(name, make)


def _imported(path: str) -> object:
    """The object of the import path ``module:attr``."""
    module, _, attr = path.partition(":")
    try:
        found = importlib.import_module(module)
    except Exception as error:  # ImportError, or whatever the module's code raises
        raise ValueError(f"--policies {path!r}: module {module!r} cannot be imported "
                         f"({error})") from error
    for part in attr.split("."):
        try:
            found = getattr(found, part)
        except AttributeError:
            raise ValueError(f"--policies {path!r}: module {module!r} has no attribute "
                             f"{attr!r}") from None
    return found


def _trial_factory(name: str, make: object) -> Callable[[int], Policy]:
    """``make`` (a policy class or factory) as a factory of trial (:func:`policy_factory`)."""
    if not callable(make):
        raise ValueError(f"--policies {name!r}: {make!r} is not a policy class or factory")
    params = inspect.signature(make).parameters
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    if "seed" in params and params["seed"].kind in named:
        return lambda t: make(seed=t)
    required = [p for p in params.values() if p.default is p.empty
                and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    if len(required) > 1 or any(p.kind is p.KEYWORD_ONLY for p in required):
        raise ValueError(f"--policies {name!r}: {make!r} needs the arguments "
                         f"{[p.name for p in required]}; a policy factory takes none, one "
                         f"(the trial seed) or seed=")
    return (lambda t: make(t)) if required else (lambda t: make())


def make_policy(name: str, trial: int) -> Policy:
    """The policy ``name`` (:func:`policy_factory`) of trial ``trial``, refused unless it has
    the :class:`~baselines.policies.Policy` methods."""
    policy = policy_factory(name)(trial)
    missing = [method for method in ("reset", "predict", "episode_options")
               if not callable(getattr(policy, method, None))]
    if missing:
        raise ValueError(f"--policies {name!r}: {policy!r} is not a policy (no callable "
                         f"{', '.join(missing)}; see baselines.policies.Policy)")
    return policy


def check_policies(policies: Sequence[str] | None) -> dict[str, bool]:
    """Each policy of a run (every paper policy when ``policies`` is None; ``zoo:NAME``
    as its model's path), paper policies first, -> whether it uses a budget (only paper
    policies can be budget-free). Each is checked, before any work: a model needs its run
    record, any other name is built for trial 0 (:func:`make_policy`)."""
    paper = {name: budgeted for name, (_, budgeted) in paper_policies().items()}
    if policies is None:
        return paper
    policies = [zoo.resolve(name) for name in policies]
    chosen = {name: budgeted for name, budgeted in paper.items() if name in policies}
    for name in policies:
        if name in paper:
            continue
        if is_model(name):
            model_algo(name)
        else:
            make_policy(name, 0)
        chosen[name] = True
    return chosen


_ENVS: dict = {}


def _set_threads(threads: int) -> None:
    """Worker initialiser: torch threads per worker (workers x threads <= cores)."""
    import torch

    torch.set_num_threads(threads)


def _init_worker(threads: int, path: list[str]) -> None:
    """Pool worker initialiser: :func:`_set_threads`, and the entries of the caller's
    ``sys.path`` (``path``) the worker lacks, so that the policies it imports import here."""
    _set_threads(threads)
    sys.path[:0] = [entry for entry in path if entry not in sys.path]


def is_model(policy: str) -> bool:
    """True when a benchmark policy names a trained model (an SB3 ``.zip``)."""
    return policy.endswith(".zip")


def policy_name(policy: str) -> str:
    """The rows' name of a policy: its own, or ``<algo>:<model>`` for a trained model."""
    policy = zoo.resolve(policy)
    if not is_model(policy):
        return policy
    algo = run_record(policy).get("config", {}).get("algo", "sb3")
    return f"{algo}:{Path(policy).stem}"


def _make_env(scenario: str, trial: int, settings: dict, observation: str = "v0"):
    """The benchmark's env of one (scenario, trial, settings), seeded by the trial."""
    import gymnasium as gym

    import wsl_gym

    return gym.make(wsl_gym.ENV_IDS[0], scenario=scenario,
                    **{"seed": trial, **settings, "observation": observation})


def _episode(job: tuple) -> dict:
    """One (scenario, policy, budget, trial) episode in a worker (envs cached per worker)."""
    scenario, name, budget, trial, settings = job
    observation = settings.get("observation", "v0")
    if is_model(name):  # a model sees what it was trained on
        observation = run_record(name).get("config", {}).get("env", {}).get("observation",
                                                                            "v0")
    key = (str(scenario), trial, observation, repr(sorted(settings.items())))
    if key not in _ENVS:
        _ENVS.clear()  # one env at a time: the queue is ordered by trial
        _ENVS[key] = _make_env(scenario, trial, settings, observation)
    if is_model(name):
        from baselines.agents import load_agent

        policy = load_agent(name, _ENVS[key])
    else:
        policy = make_policy(name, trial)
    # one env per worker (its feature banks are large), set per episode; only SS
    # policies read CIV, so the others run without it
    options = {"budget": budget, **policy.episode_options()}
    row = run_episode(policy, _ENVS[key], seed=trial, options=options)
    row.update({"scenario": Path(scenario).name, "policy": policy_name(name), "budget": budget,
                "trial": trial, "settings": settings})
    return row


def run_benchmark(scenarios: Sequence[str | Path], trials: int, budgets: Sequence[int],
                  out: str | Path, jobs: int = 2, settings: dict | None = None,
                  policies: Sequence[str] | None = None, progress: bool = True,
                  engine: str = "process", address: str | None = None) -> list[dict]:
    """Run every paper policy (or those named in ``policies``: paper policies, model paths
    or ``zoo:NAME``, :mod:`wsl_gym.zoo`, and policies of :func:`policy_factory`), each
    checked before any work, x budget x trial on each scenario; write the results into
    ``out``, beside the rows of other (scenario, policy, budget, trial) keys already there
    (the rows finished so far stay in ``results.partial.json`` until the run ends, and a
    rerun with the same env ``settings`` does not run them again). ``settings`` go to the
    env. ``jobs`` workers run the episodes on ``engine`` (:data:`ENGINES`); ``address``
    is the Ray cluster's (``"auto"``, ``"ray://host:10001"``; None: a local Ray)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; known: {', '.join(ENGINES)}")
    if address is not None and engine != "ray":
        raise ValueError(f"a Ray address ({address!r}) needs the ray engine, not {engine!r}")
    if engine == "ray":
        from baselines._ray import import_ray

        import_ray("the ray engine")  # before any work: the hint, not a late traceback
    settings = dict(settings or {})
    chosen = check_policies(policies)
    queue = []
    for scenario in scenarios:
        for t in range(trials):
            for name, budgeted in chosen.items():
                for b in (budgets if budgeted else [0]):
                    queue.append((str(scenario), name, int(b), t, settings))
    start = time.perf_counter()
    order = {_job_key(job): k for k, job in enumerate(queue)}
    partial = Path(out) / "results.partial.json"
    finished, interrupted = _partial_rows(partial, settings, set(order))
    queue = [job for job in queue if _job_key(job) not in finished]
    previous = _previous_rows(Path(out), set(order) | {_row_key(r) for r in interrupted})
    fresh = list(finished.values())

    def done(row: dict) -> None:  # finished rows survive an interrupted run
        fresh.append(row)
        atomic_write_json(partial, {"rows": interrupted + fresh})
        bar.update()

    if queue and (jobs > 1 or engine == "ray") and address is None:  # a cluster's own
        _make_seeds(queue, progress)
    with progress_bar(len(queue), "benchmark", enabled=progress, unit="episode") as bar:
        if queue:
            run = _ray_rows(queue, jobs, address) if engine == "ray" else _pool_rows(queue, jobs)
            for row in run:
                done(row)
    fresh.sort(key=lambda row: order[_row_key(row)])
    rows = previous + interrupted + fresh
    write_results(rows, out, time.perf_counter() - start)
    partial.unlink(missing_ok=True)
    return rows


def _make_seeds(queue: list[tuple], progress: bool) -> None:
    """Fit each (scenario, trial, settings)' seed detector and its kernel rows into their
    caches here, with every core, before the workers start: in the workers one would
    compute them on one core while the others wait for its lock. Only the first trials'
    that fit in a scenario's seed-cache budget: later ones would be pruned before their
    episodes, so the workers fit those when they get there."""
    envs = {(job[0], job[3], repr(sorted(job[4].items()))): job for job in queue}
    budget, made = seed_cache_budget(), defaultdict(dict)
    with progress_bar(len(envs), "seed detectors", enabled=progress,
                      unit="detector") as bar:
        for scenario, _, _, trial, settings in envs.values():
            if sum(made[scenario].values()) <= budget:
                env = _make_env(scenario, trial, settings, settings.get("observation", "v0"))
                made[scenario][env.unwrapped.seed_cache] = seed_cache_bytes(
                    env.unwrapped.seed_cache)
                env.close()
            bar.update()


def _pool_rows(queue: list[tuple], jobs: int) -> Iterator[dict]:
    """The rows of ``queue``'s jobs as they finish: here (``jobs`` 1) or over a pool of
    ``jobs`` processes."""
    if jobs == 1:
        yield from map(_episode, queue)
        return
    ctx = forkserver_context(__name__)  # the workers run _episode
    threads = max(1, (os.cpu_count() or 1) // jobs)  # no oversubscription
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_init_worker,
                             initargs=(threads, sys.path)) as pool:
        with main_not_reimported():  # the workers start at the first submits
            futures = [pool.submit(_episode, job) for job in queue]
        for future in as_completed(futures):
            yield future.result()


class _RayWorker:
    """A Ray actor of the benchmark: one process with its torch threads and its env."""

    def __init__(self, threads: int) -> None:
        _set_threads(threads)

    def ready(self) -> bool:
        """True once the actor runs (placed on a node, this module imported)."""
        return True

    def episode(self, job: tuple) -> dict:
        """One job's row (:func:`_episode`, whose env cache lives in this process)."""
        return _episode(job)


def _ray_rows(queue: list[tuple], jobs: int, address: str | None) -> Iterator[dict]:
    """The rows of ``queue``'s jobs as they finish, over ``jobs`` Ray actors (at most one
    per CPU of the cluster), each reserving its share of the cluster's CPUs as torch
    threads; the jobs go out in queue order, one to each idle actor."""
    from baselines._ray import ray_session

    with ray_session("the ray engine", address) as ray:
        from ray.util import ActorPool

        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            raise RuntimeError(f"the Ray cluster at {address or 'local'} has no CPU")
        n = max(1, min(jobs, cpus))
        threads = max(1, cpus // n)  # no oversubscription, as the pool's
        actors = [ray.remote(_RayWorker).options(num_cpus=threads).remote(threads)
                  for _ in range(n)]
        try:
            started, pending = ray.wait([a.ready.remote() for a in actors], num_returns=n,
                                        timeout=RAY_READY_SECONDS)
            if pending:
                raise RuntimeError(
                    f"{len(pending)} of {n} Ray workers ({threads} CPUs each) did not start "
                    f"within {RAY_READY_SECONDS:.0f} s on a cluster of {cpus} CPUs (fewer "
                    f"--jobs pack more easily)")
            ray.get(started)  # an actor that failed to start (e.g. no package) raises here
            yield from ActorPool(actors).map_unordered(
                lambda actor, job: actor.episode.remote(job), queue)
        finally:
            for actor in actors:
                ray.kill(actor)


def _job_key(job: tuple) -> tuple:
    scenario, name, budget, trial, _ = job
    return Path(scenario).name, policy_name(name), budget, trial


def _row_key(row: dict) -> tuple:
    return row["scenario"], row["policy"], row["budget"], row["trial"]


def _partial_rows(partial: Path, settings: dict, wanted: set[tuple]
                  ) -> tuple[dict[tuple, dict], list[dict]]:
    """The rows an interrupted run left in ``partial``: those of this run's jobs with the
    same env settings (not run again), and those of other jobs (kept in the results)."""
    if not partial.exists():
        return {}, []
    rows = json.loads(partial.read_text())["rows"]
    settings = json.loads(json.dumps(settings))  # as the rows hold them (tuples are lists)
    finished = {_row_key(r): r for r in rows
                if _row_key(r) in wanted and r.get("settings", {}) == settings}
    return finished, [r for r in rows if _row_key(r) not in wanted]


def _previous_rows(out: Path, replaced: set[tuple]) -> list[dict]:
    """Rows of an earlier run in ``out`` for other (scenario, policy, budget, trial) keys
    (kept, so one table covers both presets, more budgets and the trained agents)."""
    path = out / "results.json"
    if not path.exists():
        return []
    return [r for r in json.loads(path.read_text())["rows"] if _row_key(r) not in replaced]


def write_results(rows: list[dict], out: str | Path, seconds: float) -> None:
    """results.json, results.csv, table1.md and the figures of these rows."""
    from baselines.plots import plot_al, plot_al_ss

    out = Path(out)
    atomic_write_json(out / "results.json", {"rows": rows, "seconds": seconds})
    fields = ["scenario", "policy", "budget", "trial", "map_val", "map_test",
              "queries_used", "pseudo_labeled", "pseudo_negatives",
              "pseudo_negatives_on_objects", "pseudo_negatives_near_objects", "pseudo_boxes",
              "pseudo_boxes_correct", "pseudo_objects", "return", "wall_seconds",
              "civ_trials", "civ_extracted"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(out / "results.csv", buf.getvalue().encode())
    atomic_write_bytes(out / "table1.md", table1(rows).encode())
    for scenario in sorted({r["scenario"] for r in rows if r["budget"]}):
        names = {r["policy"] for r in rows if r["scenario"] == scenario}
        if names & set(AL_POLICIES) or any(":" in name for name in names):
            plot_al(rows, scenario, out / f"fig3_{scenario}.png")
        if any(name.endswith("+ss-positives") for name in names):
            plot_al_ss(rows, scenario, out / f"al_ss_{scenario}.png")


def _pm(values: list[float], scale: float = 100.0, unit: str = "") -> str:
    if not values:
        return "n/a"
    return f"{np.mean(values) * scale:.1f} ± {np.std(values) * scale:.1f}{unit}"


def _on_objects(rows: list[dict], scenario: str) -> str:
    """Negatives of the SS baseline on hidden objects, of all its negatives (all trials)."""
    picked = [r for r in rows if r["scenario"] == scenario and r["policy"] == "ss-baseline"]
    total = sum(r.get("pseudo_negatives", 0) for r in picked)
    on = sum(r.get("pseudo_negatives_on_objects", 0) for r in picked)
    return f"{on} of {total} ({100 * on / total:.0f}%)" if total else "n/a"


def pooled_share(rows: Sequence[dict], part: str, whole: str, missing: str = "n/a") -> str:
    """``sum(part) / sum(whole)`` over the rows that hold both counts, as a percentage
    (``missing`` when the whole is 0: no such rows, or nothing counted)."""
    picked = [r for r in rows if part in r and whole in r]
    total = sum(r[whole] for r in picked)
    return f"{100 * sum(r[part] for r in picked) / total:.0f}%" if total else missing


def _precision(rows: list[dict], scenario: str, policy: str) -> str:
    """Correct pseudo-label positives (IoU > 0.5 with a hidden object of their class) of
    all of ``policy``'s positives (all trials; rows older than this diagnostic lack it)."""
    return pooled_share([r for r in rows if r["scenario"] == scenario and r["policy"] == policy],
                        "pseudo_boxes_correct", "pseudo_boxes")


def table1(rows: list[dict]) -> str:
    """The paper's Table I layout: test mAP (×100) of Supervised, SS baseline and SS
    positives-only, and the share of stream frames pseudo-labeled, mean ± std over trials;
    also the precision of their positives and the share of the SS baseline's negatives
    that lie on a hidden object."""
    lines = ["| scenario | Supervised | SS baseline | SS positives-only | SS frames (baseline / "
             "positives-only) | SS positives correct (baseline / positives-only) | "
             "SS baseline negatives on hidden objects |",
             "|---|---|---|---|---|---|---|"]
    for scenario in sorted({r["scenario"] for r in rows if r["policy"] in BUDGET_FREE}):
        def of(name, key, scenario=scenario):
            return [r[key] for r in rows if r["scenario"] == scenario and r["policy"] == name]

        frames = {name: [r["pseudo_labeled"] / r["frames"] for r in rows
                         if r["scenario"] == scenario and r["policy"] == name]
                  for name in ("ss-baseline", "ss-positives")}
        lines.append(f"| {scenario} | {_pm(of('supervised', 'map_test'))} | "
                     f"{_pm(of('ss-baseline', 'map_test'))} | "
                     f"{_pm(of('ss-positives', 'map_test'))} | "
                     f"{_pm(frames['ss-baseline'], 100, '%')} / "
                     f"{_pm(frames['ss-positives'], 100, '%')} | "
                     f"{_precision(rows, scenario, 'ss-baseline')} / "
                     f"{_precision(rows, scenario, 'ss-positives')} | "
                     f"{_on_objects(rows, scenario)} |")
    table = "\n".join(lines) + "\n" if len(lines) > 2 else ""
    return table + _agents_table(rows)


def _agents_table(rows: list[dict]) -> str:
    """Trained agents (rows named ``<algo>:<model>``) and policies of your own (any other
    name but the paper's): test mAP (×100) per budget, mean ± std over trials; empty
    without such rows."""
    paper = paper_policies()
    others = [r for r in rows if r["policy"] not in paper]
    learned = sorted({(r["scenario"], r["policy"]) for r in others})
    if not learned:
        return ""
    budgets = sorted({r["budget"] for r in others})
    heading = ("Trained agents" if all(":" in name for _, name in learned)
               else "Trained agents and other policies")
    lines = ["", f"{heading}, test mAP (×100) by budget:", "",
             "| scenario | agent | " + " | ".join(f"budget {b}" for b in budgets) + " |",
             "|---|---|" + "---|" * len(budgets)]
    for scenario, policy in learned:
        cells = [_pm([r["map_test"] for r in rows if r["scenario"] == scenario
                      and r["policy"] == policy and r["budget"] == b]) for b in budgets]
        lines.append(f"| {scenario} | {policy} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
