"""The model zoo: trained selection policies shipped inside the package.

Each model is ``NAME.zip`` (the SB3 model) beside ``NAME.json`` (its run record, as
:func:`baselines.agents.train` wrote it, plus a ``zoo`` entry saying which seeds it was
picked from). ``zoo:NAME`` names one wherever a model's path is taken (``wsl-gym evaluate
--policy zoo:NAME``, ``wsl-gym benchmark --policies``, :func:`baselines.agents.load_agent`),
as rl-baselines3-zoo does for SB3's trained agents. ``wsl-gym zoo`` lists them.

A zoo model is the seed with the best validation score (:func:`validation_score`) among
the seeds of one training configuration: it is picked on validation streams only, so its
held-out figures (README) stay held out.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from wsl_gym._io import atomic_write_bytes, atomic_write_json

__all__ = ["PREFIX", "ZOO_DIR", "add", "describe", "names", "path", "resolve",
           "validation_score"]

ZOO_DIR = Path(__file__).parent
PREFIX = "zoo:"
LAST_EVALUATIONS = 5
"""Evaluations averaged by :func:`validation_score` (one is too noisy to pick a seed on)."""


def names(folder: Path = ZOO_DIR) -> list[str]:
    """The zoo's model names, sorted (a ``.zip`` with its ``.json`` beside it)."""
    return sorted(p.stem for p in folder.glob("*.zip") if p.with_suffix(".json").exists())


def path(name: str, folder: Path = ZOO_DIR) -> Path:
    """The ``.zip`` of the zoo model ``name``."""
    if name not in names(folder):
        raise ValueError(f"no zoo model {name!r}; the zoo has: {', '.join(names(folder))} "
                         f"(`wsl-gym zoo` lists them)")
    return folder / f"{name}.zip"


def resolve(policy: str) -> str:
    """A policy or model path as given, with ``zoo:NAME`` replaced by that model's path."""
    policy = str(policy)
    return str(path(policy[len(PREFIX):])) if policy.startswith(PREFIX) else policy


def validation_score(record: dict) -> float:
    """Mean validation return of a run record's last :data:`LAST_EVALUATIONS` evaluations."""
    returns = [e["mean_return"] for e in record.get("evaluations", [])][-LAST_EVALUATIONS:]
    if not returns:
        raise ValueError("the run record has no evaluations to pick a model on")
    return sum(returns) / len(returns)


def describe(name: str, folder: Path = ZOO_DIR) -> str:
    """One line about a zoo model, its name first: algorithm, observation, actions, budget,
    window, label cost, training scenarios, env steps and the validation score (returns
    at that label cost) it was picked on."""
    from wsl_gym.envs.stream_labeling import StreamLabelingConfig

    record = json.loads(path(name, folder).with_suffix(".json").read_text())
    config, env = record["config"], record["config"]["env"]
    actions = "query+pseudo-label" if env.get("allow_pseudo_label", True) else "query-only"
    picked = record.get("zoo", {})
    worlds = ",".join(Path(world).name for world in config["scenario"].split(","))
    budget = (f"budgets {','.join(map(str, env['budgets']))}" if env.get("budgets")
              else f"budget {env.get('budget')}")
    return (f"{name}  {config['algo']}  observation {env.get('observation', 'v0')}  {actions}  "
            f"{budget}  window {env.get('window')}  "
            f"label cost {env.get('label_cost', StreamLabelingConfig.label_cost):g}  "
            f"trained on {worlds}  {record['env_steps']:,} env steps  "
            f"validation {validation_score(record):.2f} (seed {config['seed']}, best of "
            f"{len(picked.get('candidates', [name]))})")


def add(name: str, models: Sequence[str | Path], folder: Path = ZOO_DIR) -> Path:
    """Copy into the zoo, as ``name``, the model of ``models`` (seeds of one configuration,
    each a ``.zip`` beside its run record) with the best :func:`validation_score`."""
    if not name.isidentifier():
        raise ValueError(f"zoo name {name!r}: use letters, digits and underscores")
    if not models:
        raise ValueError("no models to pick a zoo model from")
    records, scores = {}, {}
    for model in map(Path, models):
        record_path = model.with_suffix(".json")
        if not model.exists() or not record_path.exists():
            raise FileNotFoundError(f"{model} and its run record {record_path} must both exist")
        records[model] = json.loads(record_path.read_text())
        scores[model] = validation_score(records[model])
    best = max(scores, key=scores.get)  # the first of equals
    record = records[best]
    record["zoo"] = {"picked": best.stem, "on": f"validation return, mean of the last "
                     f"{LAST_EVALUATIONS} evaluations",
                     "candidates": {m.stem: round(s, 4) for m, s in scores.items()}}
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{name}.zip"
    atomic_write_bytes(target, best.read_bytes())
    atomic_write_json(target.with_suffix(".json"), record)
    return target

