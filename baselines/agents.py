"""Learned selection policies: SB3 / sb3-contrib agents trained on stream windows.

``train(TrainConfig(...), out)`` fits PPO, A2C, DQN or MaskablePPO on *training* streams
(windows of the first ``train_share`` of a scenario's stream), evaluates it periodically
on *validation* streams (windows of the rest, never trained on), keeps checkpoints and
writes ``<out>.zip`` (the SB3 model) and ``<out>.json`` (the run's config, training time,
env steps and evaluations). A run stopped part-way goes on from its last checkpoint with
``train(config, out, resume=True)``; ``train(config, out, tensorboard=DIR)`` also writes
SB3's TensorBoard logs. ``load_agent(path, env)`` gives the model back behind the
baseline policies' interface (:class:`~baselines.evaluation.SB3Agent`), so one evaluation
loop runs both; it refuses a model whose observation or action space differs from the
env's.
"""

from __future__ import annotations

import io
import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    SubprocVecEnv,
    VecEnv,
    VecEnvWrapper,
    VecMonitor,
)

import wsl_gym
from baselines.evaluation import SB3Agent, model_algo, run_episode, run_record
from wsl_gym import zoo
from wsl_gym._fork import forkserver_context, main_not_reimported
from wsl_gym._io import Claim, atomic_write_bytes, atomic_write_json
from wsl_gym._progress import progress_bar
from wsl_gym.envs import PacingShaping, SB3VecEnv, StreamLabelingVectorEnv

__all__ = ["ALGORITHMS", "ENV_FIGURES", "RUN_STATE", "TRAINING_LOCK", "EnvFigures",
           "ResumableCheckpoints", "TrainConfig", "algorithm", "checkpoint_folder",
           "checkpoints", "heldout_gains", "load_agent", "make_vec_env", "resume_seed", "train",
           "validation_env"]

ALGORITHMS = ("ppo", "a2c", "dqn", "maskable_ppo")
"""Names ``--algo`` takes: SB3's PPO, A2C, DQN and sb3-contrib's MaskablePPO."""


def algorithm(name: str) -> type:
    """The SB3 class of an algorithm name of :data:`ALGORITHMS`."""
    if name == "maskable_ppo":
        from sb3_contrib import MaskablePPO

        return MaskablePPO
    import stable_baselines3

    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}")
    return getattr(stable_baselines3, name.upper())


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``scenario``: preset or directory, or ``W`` of them (worlds),
    comma-separated or as a sequence: training env ``k`` plays world ``k mod W`` (``n_envs``
    a multiple of ``W``), validation each world ``eval_episodes / W`` times (a multiple of
    ``W`` too). ``timesteps``: env steps in all.
    ``seed``: the agent's and the training envs' (detector seed 0, the benchmark's first
    trial, unless ``env`` says otherwise). ``n_envs``: parallel envs (``SubprocVecEnv``
    when > 1). ``train_share``: the first part of the stream that training windows come
    from; validation windows come from the rest. ``env``: settings of the env
    (:class:`~wsl_gym.envs.StreamLabelingConfig`; by default 300-frame windows, budget
    10); with several ``budgets`` there, training episodes draw theirs and validation plays
    each world at each budget alike (``eval_episodes`` a multiple of worlds x budgets).
    ``eval_every`` / ``eval_episodes``: periodic evaluation on validation windows
    (env steps between evaluations, counted over all envs); ``checkpoint_every`` likewise.
    ``pace_shaping``: weight of :class:`~wsl_gym.envs.PacingShaping` on the training envs
    (0: the env's own reward; the validation envs are never shaped).
    ``hyperparameters``: keyword arguments of the algorithm (SB3's defaults otherwise).
    ``threads``: torch threads per env (default: cores / ``n_envs``). ``imitate``: a paper
    policy (:func:`~baselines.benchmark.paper_policies`) whose ``imitate_episodes``
    training episodes the actor-critic is first cloned to (:mod:`baselines.imitation`;
    ``None``: start from SB3's initial policy)."""

    algo: str = "maskable_ppo"
    scenario: str = "large-shift"
    timesteps: int = 20_000
    seed: int = 0
    n_envs: int = 2
    train_share: float = 2 / 3
    env: dict = field(default_factory=lambda: {"window": 300, "budget": 10})
    eval_every: int = 5_000
    eval_episodes: int = 2
    checkpoint_every: int = 10_000
    pace_shaping: float = 0.0
    hyperparameters: dict = field(default_factory=dict)
    threads: int | None = None
    imitate: str | None = None
    imitate_episodes: int = 40

    def __post_init__(self) -> None:
        algorithm(self.algo)
        if not isinstance(self.scenario, str):  # a sequence of worlds: one string, as recorded
            object.__setattr__(self, "scenario", ",".join(map(str, self.scenario)))
        if "" in self.worlds:
            raise ValueError(f"scenario {self.scenario!r} names an empty world")
        if self.n_envs % len(self.worlds) or self.eval_episodes % len(self.worlds):
            raise ValueError(f"n_envs ({self.n_envs}) and eval_episodes "
                             f"({self.eval_episodes}) must be multiples of the worlds in "
                             f"scenario {self.scenario!r} ({len(self.worlds)})")
        if self.eval_episodes % (len(self.worlds) * len(self.validation_budgets)):
            raise ValueError(f"eval_episodes ({self.eval_episodes}) must be a multiple of "
                             f"the worlds ({len(self.worlds)}) x the budgets "
                             f"{self.validation_budgets}")
        if self.imitate is not None:
            if len(self.worlds) > 1:
                raise ValueError("imitate needs a single training world")
            from baselines.benchmark import paper_policies

            if self.imitate not in paper_policies():
                raise ValueError(f"imitate must name a paper policy, one of "
                                 f"{sorted(paper_policies())} (found {self.imitate!r})")
            if acts_greedily(algorithm(self.algo)):
                raise ValueError(f"imitate needs an actor-critic algorithm (ppo, a2c, "
                                 f"maskable_ppo), not {self.algo}")
            if self.imitate_episodes < 1:
                raise ValueError(f"imitate_episodes must be >= 1 (found "
                                 f"{self.imitate_episodes})")
        if self.timesteps < 1 or self.n_envs < 1:
            raise ValueError(f"timesteps and n_envs must be >= 1 (found {self.timesteps}, "
                             f"{self.n_envs})")
        if not 0 < self.train_share < 1:
            raise ValueError(f"train_share must be in (0, 1) (found {self.train_share})")

    @property
    def worlds(self) -> list[str]:
        """The scenarios of ``scenario``, one per world."""
        return self.scenario.split(",")

    @property
    def validation_budgets(self) -> list[int | None]:
        """The budgets validation plays each world at: the env's ``budgets``, or ``[None]``
        (its one ``budget``)."""
        return list(self.env.get("budgets") or [None])


def _make_env(scenario: str, settings: dict, seed: int, threads: int, shaping: float):
    def init() -> gym.Env:
        import torch

        torch.set_num_threads(threads)  # envs x threads <= cores: no oversubscription
        env = gym.make(wsl_gym.ENV_IDS[0], scenario=scenario, **settings)
        env = Monitor(PacingShaping(env, shaping) if shaping else env)
        env.reset(seed=seed)
        return env

    return init


def stream_split(scenario: str, train_share: float) -> tuple[tuple[int, int], tuple[int, int]]:
    """(training, validation) frame ranges of a scenario's stream."""
    from wsl_gym.data import load_scenario
    from wsl_gym.envs.assets import resolve_scenario

    n = len(load_scenario(resolve_scenario(scenario)).stream)
    cut = int(round(n * train_share))
    if not 0 < cut < n:
        raise ValueError(f"train_share {train_share} leaves no training or validation frames "
                         f"in a {n}-frame stream")
    return (0, cut), (cut, n)


class CachedActionMasks(VecEnvWrapper):
    """MaskablePPO's ``env_method("action_masks")`` answered from the ``action_mask`` of
    the last step's (or reset's) infos: one round trip to the workers per step, not two."""

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self._masks = [info["action_mask"] for info in self.venv.reset_infos]
        return obs

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self._masks = [(self.venv.reset_infos[k] if done else info)["action_mask"]
                       for k, (done, info) in enumerate(zip(dones, infos, strict=True))]
        return obs, rewards, dones, infos

    def env_method(self, method_name: str, *args, indices=None, **kwargs) -> list:
        if method_name == "action_masks" and not args and not kwargs:
            return [self._masks[k] for k in self._get_indices(indices)]
        return self.venv.env_method(method_name, *args, indices=indices, **kwargs)


def make_vec_env(scenario: str, settings: dict | Sequence[dict], n_envs: int, seed: int,
                 threads: int | None = None, shaping: float = 0.0,
                 in_process: bool = False) -> VecEnv:
    """``n_envs`` monitored envs, env ``k`` seeded ``seed + k``: in this process over one
    loaded scenario (:class:`~wsl_gym.envs.SB3VecEnv`, 1.5x-1.8x the env steps per second
    of worker processes here), or, with :class:`~wsl_gym.envs.PacingShaping` of weight
    ``shaping`` > 0 (a wrapper of single envs) or several worlds (``scenario`` comma-separated,
    env ``k`` on world ``k mod W`` with ``settings[k mod W]``), in ``SubprocVecEnv`` workers
    when ``n_envs`` > 1 and not ``in_process``, each with ``threads`` torch threads (default:
    cores / ``n_envs``; in this process ``threads``, when given, is this process's)."""
    worlds = scenario.split(",")
    per_world = [settings] * len(worlds) if isinstance(settings, dict) else list(settings)
    if len(per_world) != len(worlds):
        raise ValueError(f"{len(per_world)} settings for the {len(worlds)} worlds of "
                         f"{scenario!r}")
    if not shaping and len(worlds) == 1:
        if threads:
            torch.set_num_threads(threads)  # this process steps every env
        venv = SB3VecEnv(StreamLabelingVectorEnv(n_envs, scenario=scenario, **per_world[0]))
        venv.seed(seed)
        return VecMonitor(venv)
    threads = threads or max(1, (os.cpu_count() or 1) // (1 if in_process else n_envs))
    fns = [_make_env(worlds[k % len(worlds)], per_world[k % len(worlds)], seed + k, threads,
                     shaping) for k in range(n_envs)]
    if n_envs == 1 or in_process:
        return CachedActionMasks(DummyVecEnv(fns))
    with main_not_reimported():
        forkserver_context(__name__)  # the envs' makers; SB3 takes the context by name
        return CachedActionMasks(SubprocVecEnv(fns, start_method="forkserver"))


class _ProgressBar(BaseCallback):
    """A tqdm bar over the run's env steps, from ``done`` (quiet off-terminal and under CI)."""

    def __init__(self, total: int, done: int = 0) -> None:
        super().__init__()
        self.total, self.done = total, done

    def _on_training_start(self) -> None:
        self.bar = progress_bar(self.total, "train", unit="step")
        self.bar.update(self.done)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


ENV_FIGURES = ("map_val", "queries_used", "pseudo_labeled")
"""The env's ``info`` entries :class:`EnvFigures` logs at each training episode's end."""


class EnvFigures(BaseCallback):
    """Records each finished training episode's :data:`ENV_FIGURES` as ``env/<name>`` in
    SB3's logger, the mean over the episodes since its last dump (beside SB3's own
    ``rollout/ep_rew_mean``)."""

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done:
                for name in ENV_FIGURES:
                    self.logger.record_mean(f"env/{name}", info[name])
        return True


class CIVCacheShare(BaseCallback):
    """Every ``every`` env steps (and at the end), the training envs' CIV trials since the
    last mark and the share of them whose stitched image came from the cache, not the
    extractor (each env's :attr:`~wsl_gym.envs.StreamLabelingEnv.civ_counts`): ``marks``,
    for the run record (``marks`` given: appended to it, e.g. the checkpoints' state, so
    that an interrupted or resumed run keeps the earlier parts' marks)."""

    def __init__(self, every: int = 10_000, marks: list | None = None) -> None:
        super().__init__()
        self.every, self.marks = every, [] if marks is None else marks
        self._marked = (0, 0)
        self._next: int | None = None

    def _on_step(self) -> bool:
        if self._next is None:
            self._next = (self.num_timesteps // self.every + 1) * self.every
        if self.num_timesteps >= self._next:
            self.mark()
            self._next += self.every
        return True

    def _on_training_end(self) -> None:
        self.mark()

    def mark(self) -> None:
        trials, extracted = _civ_counts(self.training_env)
        new_trials, new_extracted = trials - self._marked[0], extracted - self._marked[1]
        if new_trials > 0:
            self.marks.append({"timesteps": int(self.num_timesteps), "civ_trials": new_trials,
                               "stitched_images_extracted": new_extracted,
                               "share_from_cache": 1 - new_extracted / new_trials})
        self._marked = (trials, extracted)


EVALUATION_COSTS = ("seconds", "civ_trials", "stitched_images_extracted")
"""What :func:`evaluation_on_free_cores` records of each evaluation, beside its returns."""


def evaluation_on_free_cores(eval_cls: type[EvalCallback], threads: int) -> type[EvalCallback]:
    """``eval_cls`` (SB3's evaluation callback or sb3-contrib's masked one) evaluating on
    ``threads`` torch threads, then back to this process's own: the training workers wait
    for an evaluation, so their cores are free (a cold evaluation extracts stitched images
    for CIV). It keeps each evaluation's :data:`EVALUATION_COSTS` in ``costs``, in the
    order of ``evaluations_timesteps``."""

    class Evaluation(eval_cls):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.costs: list[dict] = []

        def _on_step(self) -> bool:
            if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
                return super()._on_step()
            before = _civ_counts(self.eval_env)
            own = torch.get_num_threads()
            torch.set_num_threads(threads)
            started = time.perf_counter()
            try:
                return super()._on_step()
            finally:
                torch.set_num_threads(own)
                trials, extracted = (a - b for a, b in zip(_civ_counts(self.eval_env), before,
                                                           strict=True))
                self.costs.append(dict(zip(EVALUATION_COSTS, (
                    time.perf_counter() - started, trials, extracted), strict=True)))

    Evaluation.__name__ = Evaluation.__qualname__ = f"{eval_cls.__name__}OnFreeCores"
    return Evaluation


def _civ_counts(venv: VecEnv) -> tuple[int, int]:
    """CIV trials and stitched images extracted by ``venv``'s envs so far."""
    counts = venv.get_attr("civ_counts")
    return sum(t for t, _ in counts), sum(e for _, e in counts)


TENSORBOARD_HINT = "pip install 'wsl-gym[tensorboard]'"


def _import_tensorboard() -> None:
    """Import TensorBoard, SB3's writer of its logs; an ImportError (``name="tensorboard"``)
    with the install command when it is missing."""
    try:
        import tensorboard  # noqa: F401
    except ImportError as error:
        raise ImportError(f"--tensorboard needs TensorBoard: {TENSORBOARD_HINT}",
                          name="tensorboard") from error


def acts_greedily(cls: type) -> bool:
    """True for value-based algorithms (DQN): their non-deterministic actions are
    epsilon-greedy exploration drawn from numpy's global generator, not a policy to sample,
    so they are evaluated greedily."""
    from stable_baselines3 import DQN

    return issubclass(cls, DQN)


def planned_timesteps(model, timesteps: int, done: int = 0) -> tuple[int, str]:
    """The env steps a run of ``timesteps`` ends at when ``model`` has ``done`` of them, and
    why they differ when they do: SB3 collects whole rollouts, of ``n_steps`` per env (PPO,
    A2C, MaskablePPO) or ``train_freq`` steps of all envs (DQN; a ``train_freq`` in
    episodes is not planned)."""
    n_envs = model.get_env().num_envs
    if isinstance(model, OnPolicyAlgorithm):
        per = model.n_steps * n_envs
        why = f"SB3 completes whole rollouts of n_steps {model.n_steps} x {n_envs} envs"
    elif model.train_freq.unit.value == "step":
        per = model.train_freq.frequency * n_envs
        why = (f"SB3 collects train_freq {model.train_freq.frequency} steps x {n_envs} envs "
               f"at a time")
    else:
        return timesteps, ""
    return done + -(-(timesteps - done) // per) * per, f"{why} = {per} steps"


RUN_STATE = "run.json"
"""The file of ``<out>_checkpoints/`` that makes a run resumable: its config, its parts (one
per start or resume) and its checkpoints (steps, seconds of training kept, evaluations)."""


TRAINING_LOCK = ".training.lock"
"""The file of ``<out>_checkpoints/`` that a training run of ``out`` holds locked: a second
process that would train the same ``out`` is refused, not let in to mix checkpoints."""


def checkpoint_folder(out: str | Path) -> Path:
    """Where :func:`train` keeps the checkpoints of the model ``out`` (``.zip`` or not)."""
    out = Path(out).with_suffix("")
    return out.parent / f"{out.name}_checkpoints"


class ResumableCheckpoints(BaseCallback):
    """Saves a checkpoint into ``folder`` every ``every`` env steps, at the first rollout
    boundary past each multiple: after SB3's update, so the weights, the step count and the
    schedules agree, and a resumed run collects its next rollout as the unbroken run would.
    A checkpoint is ``<name>_<steps>_steps.zip``, an off-policy algorithm's replay buffer
    (``<name>_replay_buffer_<steps>_steps.pkl``, the latest only) and ``state`` (the
    :data:`RUN_STATE`) with the checkpoint appended; each is written to a temp file and
    renamed, the state last, so a run stopped at any moment leaves its last checkpoint whole."""

    def __init__(self, folder: Path, name: str, every: int, state: dict,
                 evaluation: EvalCallback) -> None:
        super().__init__()
        self.folder, self.name, self.every = folder, name, every
        self.state, self.evaluation = state, evaluation
        self.part = state["parts"][-1]
        self.seconds_before = sum(p["seconds"] for p in state["parts"][:-1])

    def _on_training_start(self) -> None:
        self.started = time.perf_counter()
        self.next_due = (self.model.num_timesteps // self.every + 1) * self.every

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps >= self.next_due:
            self.next_due = (self.model.num_timesteps // self.every + 1) * self.every
            self.save()

    def _on_step(self) -> bool:
        return True

    def save(self, checkpoint: bool = True) -> None:
        """Write the state at the model's step count and, with ``checkpoint``, the model and
        its replay buffer first; at a run's end only the state (its model is ``<out>.zip``)."""
        steps = int(self.model.num_timesteps)
        self.part.update(to_steps=steps, seconds=time.perf_counter() - self.started)
        if checkpoint:
            model = io.BytesIO()
            self.model.save(model)
            atomic_write_bytes(self.folder / checkpoint_file(self.name, steps),
                               model.getvalue())
            buffer = getattr(self.model, "replay_buffer", None)
            if buffer is not None:
                pickled = io.BytesIO()
                self.model.save_replay_buffer(pickled)
                atomic_write_bytes(self.folder / replay_buffer_file(self.name, steps),
                                   pickled.getvalue())
            evaluation = self.evaluation
            self.state["checkpoints"].append({
                "steps": steps, "seconds": self.seconds_before + self.part["seconds"],
                "replay_buffer": buffer is not None,
                "evaluations": [
                    {"timesteps": int(t), "returns": np.asarray(r).tolist(),
                     "lengths": np.asarray(n).tolist(), **cost}
                    for t, r, n, cost in zip(evaluation.evaluations_timesteps,
                                             evaluation.evaluations_results,
                                             evaluation.evaluations_length, evaluation.costs,
                                             strict=True)]})
        atomic_write_json(self.folder / RUN_STATE, self.state)
        if checkpoint:
            for old in self.folder.glob(replay_buffer_file(self.name, "*")):
                if old.name != replay_buffer_file(self.name, steps):
                    old.unlink(missing_ok=True)


def checkpoint_file(name: str, steps: int | str) -> str:
    """The file name of run ``name``'s model at ``steps`` in its checkpoint folder."""
    return f"{name}_{steps}_steps.zip"


def replay_buffer_file(name: str, steps: int | str) -> str:
    """The file name of run ``name``'s replay buffer at ``steps`` in its checkpoint folder."""
    return f"{name}_replay_buffer_{steps}_steps.pkl"


def _portable(obj):
    """``obj`` as it comes back from JSON (tuples as lists), for comparing configs."""
    return json.loads(json.dumps(obj))


def _recorded_config(recorded: dict) -> dict:
    """A config as a record or run state holds it, with the settings added since it was
    written at their defaults (which is what that run trained with)."""
    return {**_portable(asdict(TrainConfig())), **recorded}


def _run_state(folder: Path, config: TrainConfig, resume: bool) -> dict:
    """The state a run of ``config`` starts from: a new one, or with ``resume`` the
    :data:`RUN_STATE` of ``folder``, which must hold the same settings but
    ``timesteps``. A new run refuses a folder that holds an earlier run's checkpoints."""
    path = folder / RUN_STATE
    found = any(folder.glob(checkpoint_file("*", "*")))
    fresh = {"config": _portable(asdict(config)), "parts": [], "checkpoints": []}
    if not resume:
        if path.exists() or found:
            raise FileExistsError(
                f"{folder} holds checkpoints of an earlier run: resume it (--resume) or "
                f"delete the folder to train from the start")
        return fresh
    if not path.exists():
        if found:
            raise ValueError(f"{folder} has checkpoints but no {RUN_STATE} (written before "
                             f"runs could resume): it cannot be resumed")
        print(f"nothing to resume in {folder}: training from the start", flush=True)
        return fresh
    try:
        state = json.loads(path.read_text())
        theirs = _recorded_config(state["config"])
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path} is not a run state ({error})") from error
    ours = fresh["config"]
    for key in sorted((set(theirs) | set(ours)) - {"timesteps"}):
        if theirs.get(key) != ours.get(key):
            raise ValueError(f"{path}: the run was trained with {key}={theirs.get(key)!r}, "
                             f"not {ours.get(key)!r}; resume it with its own settings (only "
                             f"the timesteps may change)")
    state["config"] = ours
    if not state["checkpoints"]:
        print(f"no checkpoint in {folder} yet: training from the start", flush=True)
        return fresh
    last = state["checkpoints"][-1]
    # the steps a part ran after its last checkpoint are lost: drop them from its record
    state["parts"] = [p for p in state["parts"] if p["from_steps"] < last["steps"]]
    state["parts"][-1].update(to_steps=last["steps"],
                              seconds=last["seconds"] - sum(p["seconds"]
                                                            for p in state["parts"][:-1]))
    return state


def resume_seed(seed: int, steps: int) -> int:
    """The seed of the part of run ``seed`` that resumes at ``steps`` (its envs' windows
    and the agent's draws): another stream of episodes than the part before, the same for
    every resume of that checkpoint."""
    return int(np.random.SeedSequence([seed, steps]).generate_state(1)[0] >> 1)


def _restore_evaluations(evaluation: EvalCallback, checkpoint: dict, n_calls: int) -> None:
    """Give the evaluation callback the evaluations up to ``checkpoint`` and its place in
    the schedule, so that it evaluates at the steps the unbroken run would."""
    for entry in checkpoint["evaluations"]:
        evaluation.evaluations_timesteps.append(entry["timesteps"])
        evaluation.evaluations_results.append(entry["returns"])
        evaluation.evaluations_length.append(entry["lengths"])
        evaluation.costs.append({k: entry[k] for k in EVALUATION_COSTS if k in entry})
    if checkpoint["evaluations"]:
        means = [np.mean(e["returns"]) for e in checkpoint["evaluations"]]
        evaluation.best_mean_reward, evaluation.last_mean_reward = max(means), means[-1]
    evaluation.n_calls = n_calls


def train(config: TrainConfig, out: str | Path, progress: bool = True,
          resume: bool = False, tensorboard: str | Path | None = None) -> dict:
    """Train ``config`` and write ``<out>.zip``, ``<out>.json`` and ``<out>_checkpoints/``
    (checkpoints, :data:`RUN_STATE` and SB3's ``evaluations.npz``); returns the JSON's
    content. With ``resume``, a run of the same settings stopped part-way goes on from its
    last checkpoint to ``config.timesteps`` (which may differ from the first part's); the
    episodes in flight restart, and the steps after that checkpoint are trained again.
    The record's ``parts`` list the starts, ``train_seconds`` sums the training kept. A
    second process training the same ``out`` at once is refused (:data:`TRAINING_LOCK`).
    With ``tensorboard``, SB3 writes its TensorBoard logs (``rollout/``, ``train/``,
    ``eval/``, and :class:`EnvFigures`' ``env/``) into ``<tensorboard>/<out name>_<run>``
    (a resumed run goes on in its latest one; the record's ``tensorboard`` names it);
    without, SB3's logger has no outputs (its default would leave an empty
    /tmp/SB3-<time> folder). Logging is no training setting: a run may resume with or
    without it."""
    if tensorboard is not None:
        _import_tensorboard()  # before any work: the hint, not a late traceback
    out = Path(out).with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    folder = checkpoint_folder(out)
    record = run_record(out)
    if resume and _recorded_config(record.get("config", {})) == _portable(asdict(config)) and (
            record.get("env_steps", 0) >= record.get("timesteps_planned", np.inf)):
        print(f"{out} is trained to {record['env_steps']} env steps already", flush=True)
        return record
    claim = Claim.take(folder / TRAINING_LOCK)
    if claim is None:
        raise BlockingIOError(f"{out} is being trained by another process (it holds "
                              f"{folder / TRAINING_LOCK})")
    try:
        return _train(config, out, folder, progress, resume, tensorboard)
    finally:
        claim.release(done=False)


def validation_env(config: TrainConfig, ranges: list[tuple[int, int]], settings: dict
                   ) -> VecEnv:
    """The validation envs of a run, in this process: one per (budget, world) of
    :attr:`TrainConfig.validation_budgets` x :attr:`TrainConfig.worlds`, on that world's
    validation frame ``ranges``, so every world is played at every budget alike."""
    budgets = config.validation_budgets
    per_env = [{**settings, "stream_range": frames,
                **({} if budget is None else {"budget": budget, "budgets": None})}
               for budget in budgets for frames in ranges]
    return make_vec_env(",".join(config.worlds * len(budgets)), per_env, len(per_env),
                        10_000 + config.seed, config.threads, in_process=True)


def _train(config: TrainConfig, out: Path, folder: Path, progress: bool, resume: bool,
           tensorboard: str | Path | None) -> dict:
    state = _run_state(folder, config, resume)
    last = state["checkpoints"][-1] if state["checkpoints"] else None
    done = last["steps"] if last else 0
    seed = resume_seed(config.seed, done) if last else config.seed
    state["parts"].append({"from_steps": done, "to_steps": done, "seconds": 0.0, "seed": seed})
    splits = [stream_split(world, config.train_share) for world in config.worlds]
    settings = {"seed": 0, "report_test": False, **config.env}  # no test mAP: unread
    envs = make_vec_env(config.scenario, [{**settings, "stream_range": train}
                                          for train, _ in splits],
                        config.n_envs, seed, config.threads, config.pace_shaping)
    eval_env = validation_env(config, [val for _, val in splits], settings)
    cls = algorithm(config.algo)
    if config.algo == "maskable_ppo":
        from sb3_contrib.common.maskable.callbacks import MaskableEvalCallback as Eval
    else:
        Eval = EvalCallback
    cores = os.cpu_count() or 1
    Eval = evaluation_on_free_cores(Eval, min(cores, config.n_envs * (
        config.threads or max(1, cores // config.n_envs))))
    every = max(1, config.eval_every // config.n_envs)
    evaluation = Eval(eval_env, n_eval_episodes=config.eval_episodes, eval_freq=every,
                      log_path=str(folder), deterministic=acts_greedily(cls), verbose=0)
    saver = ResumableCheckpoints(folder, out.name, config.checkpoint_every, state, evaluation)
    civ_share = CIVCacheShare(marks=state.setdefault("civ_cache", []))
    callbacks = [evaluation, saver, civ_share]
    if progress:
        callbacks.append(_ProgressBar(config.timesteps, done))
    if last:
        model = cls.load(folder / checkpoint_file(out.name, done), env=envs, device="cpu")
        if last["replay_buffer"]:
            model.load_replay_buffer(folder / replay_buffer_file(out.name, done))
        model.set_random_seed(seed)
        _restore_evaluations(evaluation, last, done // config.n_envs)
        print(f"resuming {out} at {done} env steps (checkpoint of {folder})", flush=True)
    else:
        model = cls("MlpPolicy", envs, seed=seed, verbose=0, device="cpu",
                    **config.hyperparameters)
        if config.imitate:
            state["imitation"] = _imitate(model, config, {**settings,
                                                          "stream_range": splits[0][0]})
    if tensorboard is None:  # SB3's default logger makes an empty /tmp/SB3-<time> folder
        model.set_logger(Logger(folder=None, output_formats=[]))  # per run
    else:  # SB3 makes its logger at learn(): tensorboard output only (verbose 0)
        model.tensorboard_log = str(tensorboard)
        callbacks.append(EnvFigures())
    planned, why = planned_timesteps(model, config.timesteps, done)
    if planned != config.timesteps:
        print(f"training {planned} env steps, not {config.timesteps}: {why}", flush=True)
    threads = torch.get_num_threads()
    if isinstance(envs, CachedActionMasks) and config.n_envs > 1:  # the workers have the
        torch.set_num_threads(1)  # cores; the policy's small products are fast on one
    try:
        with warnings.catch_warnings():
            # one world over several budgets validates on envs of another vector-env type
            # than its training envs': harmless, nothing (no VecNormalize) is synced
            warnings.filterwarnings("ignore", "Training and eval env are not of the same type")
            model.learn(config.timesteps - done, callback=callbacks,
                        reset_num_timesteps=not last, tb_log_name=out.name)
    finally:
        torch.set_num_threads(threads)
        envs.close()
        eval_env.close()
    buffer = io.BytesIO()  # written whole or not at all, as the checkpoints are
    model.save(buffer)
    atomic_write_bytes(Path(str(out) + ".zip"), buffer.getvalue())
    saver.save(checkpoint=False)
    imitation = state.get("imitation")
    seconds = sum(p["seconds"] for p in state["parts"]) + (imitation or {}).get("seconds", 0)

    def one_or_each(ranges: list) -> list:
        return ranges[0] if len(ranges) == 1 else ranges

    record = {
        "config": asdict(config), "timesteps_planned": planned,
        # one world: its (start, stop); several: one (start, stop) per world, in order
        "train_range": one_or_each([list(train) for train, _ in splits]),
        "validation_range": one_or_each([list(val) for _, val in splits]),
        "train_seconds": seconds,
        "env_steps": int(model.num_timesteps),
        # training env steps per second of learn(): updates and evaluations included
        "env_steps_per_second": int(model.num_timesteps) / seconds,
        "observation_shape": list(envs.observation_space.shape),
        "evaluations": [{"timesteps": int(t), "mean_return": float(np.mean(r))}
                        for t, r in zip(evaluation.evaluations_timesteps,
                                        evaluation.evaluations_results, strict=True)],
        # what each evaluation cost (seconds, CIV trials, stitched images extracted)
        "evaluation_costs": [{"timesteps": int(t), **cost} for t, cost in zip(
            evaluation.evaluations_timesteps, evaluation.costs, strict=True) if cost],
        "parts": state["parts"],
    }
    if civ_share.marks:  # per 10,000 steps, every part's (in the checkpoints' state)
        record["civ_cache"] = civ_share.marks
    if imitation:
        record["imitation"] = imitation
    if tensorboard is not None:
        record["tensorboard"] = model.logger.get_dir()
    atomic_write_json(out.with_suffix(".json"), record)
    return record


def _imitate(model, config: TrainConfig, settings: dict) -> dict:
    """Clone ``model`` to ``config.imitate``'s episodes on a training env of ``settings``
    (seeded apart from the training envs); the record of it (:mod:`baselines.imitation`)."""
    from baselines.benchmark import paper_policies
    from baselines.imitation import clone, demonstrations

    started = time.perf_counter()
    env = gym.make(wsl_gym.ENV_IDS[0], scenario=config.scenario, **settings)
    policy = paper_policies()[config.imitate][0](config.seed)
    demos = demonstrations(policy, env, config.imitate_episodes, 20_000 + config.seed,
                           model.gamma)
    env.close()
    fit = clone(model, demos, seed=config.seed)
    print(f"cloned {config.imitate} from {len(demos.actions)} env steps: agreement "
          f"{fit['agreement']:.3f}, critic error {fit['value_mse']:.3g}", flush=True)
    return {"policy": config.imitate, "episodes": demos.episodes,
            "env_steps": len(demos.actions), "mean_return": demos.mean_return, **fit,
            "seconds": time.perf_counter() - started}


def load_agent(path: str | Path, env: gym.Env | None = None,
               deterministic: bool = False) -> SB3Agent:
    """The model saved at ``path`` (``.zip``; its ``.json`` says the algorithm) as a policy
    (sampled or argmax actions, :class:`~baselines.evaluation.SB3Agent`; DQN always argmax,
    :func:`acts_greedily`). With ``env``, a model trained on other observation or action
    spaces is refused. ``zoo:NAME`` loads a model of the package's zoo (:mod:`wsl_gym.zoo`)."""
    path = Path(zoo.resolve(str(path)))
    model = algorithm(model_algo(path)).load(path, device="cpu")
    if env is not None:
        for what in ("observation_space", "action_space"):
            theirs, ours = getattr(model, what), getattr(env, what)
            if theirs.shape != ours.shape or type(theirs) is not type(ours) or (
                    isinstance(ours, gym.spaces.Discrete) and theirs.n != ours.n):
                raise ValueError(f"model {path} was trained on the {what} {theirs}, this env "
                                 f"has {ours}: it cannot act here")
    trained_with = run_record(path)["config"].get("env", {})
    return SB3Agent(model, name=path.stem, trained_with=trained_with,
                    deterministic=deterministic or acts_greedily(type(model)))


def checkpoints(model: str | Path, every: int | None = None) -> list[tuple[int, Path]]:
    """``(env steps, path)`` of a trained model's checkpoints (``<out>_checkpoints/``, as
    :func:`train` writes them) and of the final model, in training order. ``every``: of the
    checkpoints, only the first at or past each multiple of ``every`` env steps (0
    included: the first one is kept)."""
    if every is not None and every < 1:
        raise ValueError(f"every must be a positive number of env steps, not {every}")
    model = Path(model)
    found = []
    for path in checkpoint_folder(model).glob(checkpoint_file(model.stem, "*")):
        steps = path.stem[len(model.stem) + 1:-len("_steps")]
        if steps.isdigit():
            found.append((int(steps), path))
    found.sort()
    if every is not None:
        kept = {}
        for steps, path in found:
            kept.setdefault(steps // every, (steps, path))
        found = [kept[k] for k in sorted(kept)]
    return found + [(run_record(model)["env_steps"], model)]


def heldout_gains(model: str | Path, scenario: str | Path, trials: int, window: int | None,
                  seed_maps: dict | None = None, every: int | None = None
                  ) -> dict[int, list[float]]:
    """Held-out test mAP gain (points over the seed alone, Supervised, of the same trial)
    of each checkpoint of ``model`` (:func:`checkpoints`), per trial: each plays the
    benchmark's episode of ``trials`` trials on ``scenario`` at its training budget (the
    env's ``budget``; ``wsl-gym train --budget 10,40`` records the largest), with
    its training env settings, frames ``window`` at a time (None: whole streams).
    ``seed_maps``: a dict shared between calls on the same scenario and window, so that
    each trial's Supervised episode is played once. ``every``: as :func:`checkpoints`'s."""
    record = run_record(model)
    if not record.get("config"):
        raise FileNotFoundError(f"no run record {Path(model).with_suffix('.json')} beside "
                                f"the model {model}")
    config = record["config"]
    cls, settings = algorithm(config["algo"]), config["env"]
    agents = [(steps, SB3Agent(cls.load(path, device="cpu"), name=path.stem,
                               trained_with=settings, deterministic=acts_greedily(cls)))
              for steps, path in checkpoints(model, every)]
    gains: dict[int, list[float]] = {}
    for trial in range(trials):
        env, seed_map = _heldout_trial(scenario, trial, window, seed_maps,
                                       settings.get("observation", "v0"))
        for steps, agent in agents:
            row = run_episode(agent, env, seed=trial,
                              options={"budget": settings["budget"], **agent.episode_options()})
            gains.setdefault(steps, []).append(100 * (row["map_test"] - seed_map))
        env.close()
    return gains


def heldout_reference_gains(policy: str, scenario: str | Path, trials: int,
                            window: int | None, budget: int, seed_maps: dict | None = None
                            ) -> list[float]:
    """Held-out test mAP gain (points over the seed alone of the same trial) of the
    heuristic ``policy`` (:func:`baselines.benchmark.make_policy`) at ``budget``, per trial:
    the episodes :func:`heldout_gains` plays, a level to set the checkpoints against
    (``seed_maps`` as there)."""
    from baselines.benchmark import make_policy

    gains = []
    for trial in range(trials):
        env, seed_map = _heldout_trial(scenario, trial, window, seed_maps)
        heuristic = make_policy(policy, trial)
        row = run_episode(heuristic, env, seed=trial,
                          options={"budget": budget, **heuristic.episode_options()})
        gains.append(100 * (row["map_test"] - seed_map))
        env.close()
    return gains


def _heldout_trial(scenario: str | Path, trial: int, window: int | None,
                   seed_maps: dict | None, observation: str = "v0") -> tuple[gym.Env, float]:
    """The benchmark's env of ``trial`` on ``scenario`` and the test mAP of its seed alone
    (Supervised; taken from ``seed_maps`` when it holds the trial, else played and kept
    there: it does not depend on the observation)."""
    from baselines.benchmark import paper_policies

    env = gym.make(wsl_gym.ENV_IDS[0], scenario=scenario, seed=trial, observation=observation,
                   **({} if window is None else {"window": window}))
    seed_maps = {} if seed_maps is None else seed_maps
    key = (str(scenario), trial, window)
    if key not in seed_maps:
        supervised = paper_policies()["supervised"][0](trial)
        seed_maps[key] = run_episode(supervised, env, seed=trial, options={
            "budget": 0, **supervised.episode_options()})["map_test"]
    return env, seed_maps[key]
