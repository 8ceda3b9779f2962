"""StreamLabelingEnv: skip, query or pseudo-label each frame of a robot's stream."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from numbers import Integral
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from wsl_gym._device import checked_device
from wsl_gym.data.boxes import box_iou
from wsl_gym.data.images import read_image
from wsl_gym.detector.bank import BANK_ROWS, Detections, FrameBank
from wsl_gym.detector.online import DETECTION_THRESHOLD, DetectorConfig
from wsl_gym.envs.assets import SEED_ROWS, load_assets
from wsl_gym.metrics.errors import stacked_top_detection_errors
from wsl_gym.metrics.voc import StackedBoxes, evaluate_stacked
from wsl_gym.scoring.civ import CIVConfig, CrossImageValidator

__all__ = ["Action", "StreamLabelingConfig", "StreamLabelingEnv", "StreamPool"]


class Action(IntEnum):
    """The three actions: ``SKIP`` (0) leaves the frame unlabeled; ``QUERY`` (1) asks the
    human (the oracle's ground truth is added, one unit of budget); ``PSEUDO_LABEL`` (2)
    adds the detector's own detections >= ``score_threshold`` as labels."""

    SKIP = 0
    QUERY = 1
    PSEUDO_LABEL = 2


@dataclass(frozen=True)
class StreamLabelingConfig:
    """Every setting of :class:`StreamLabelingEnv`; ``gym.make(id, **kwargs)`` overrides.

    ``budget``: queries per episode. ``budgets``: several budgets, one drawn per episode
    (uniformly, from the episode's seed, after the window's start) in place of ``budget``,
    for one agent over many budgets (``observation="v2"`` shows it the budget);
    ``reset``'s ``options["budget"]`` still fixes one. ``label_cost``: reward charged per query.
    ``reward_scale``: multiplies the val mAP gain (100: reward in mAP points).
    ``pseudo_label``: ``"positives"`` adds only the confident detections (the paper's SS
    positives-only), ``"all"`` also the frame's background RoIs as negatives (SS baseline).
    ``retrain_every``: frames between retrains (and one at the end of the episode).
    ``window``: frames per episode (``None``: the whole stream; else a window whose start
    ``reset`` draws). ``stream_range``: ``(start, stop)``, the part of the stream episodes
    come from (``None``: all of it), so one stream gives training and validation streams
    that never overlap. ``score_threshold``: a detection counts (pseudo-labels, CIV, the
    AL-candidate flag) at this score (0, the classifiers' decision boundary; the paper's 0.5
    assumes better-fitted scores, see
    :data:`~wsl_gym.detector.online.DETECTION_THRESHOLD`). ``seed``: the seed model's
    (Nyström centres, Minibootstrap order; each seed is fitted once and cached). CIV's
    trials draw from ``civ.seed``, fixed by default, so the disk cache of stitched images
    serves every detector seed. ``cross_validate``: run CIV on each frame's confident detections
    (``False`` leaves the observation's ``civ_score`` and ``civ_passed`` at 0: for agents
    that never pseudo-label, it saves the CIV work). ``allow_pseudo_label``: ``False``
    makes the env query-only (``action_masks()`` hides pseudo-label, and an unmasked one
    is a skip flagged ``info["invalid_action"]``): for AL agents, which would otherwise
    pseudo-label blindly without CIV. ``report_test``: ``False`` skips the test mAP at the
    episode's end (``info`` then has no ``map_test``; ~0.1 s on a 500-frame test split, which
    training never reads). ``civ_rows_on_disk`` (default): keep each stitched image's kernel rows
    on disk in one memory-mapped store per detector seed (``features/civ/rows-<basis>-<kind>/``,
    1.5 MB an image with the exact ``civ.rows="float32"``, 0.76 MB with ``"int16"``), so
    later episodes and processes of the same seed score them there instead of computing
    them again; the whole CIV cache stays within what the scenario's seed caches leave of
    ``WSL_GYM_CACHE_GB`` (10), at most ``WSL_GYM_CIV_CACHE_GB`` (8), the least recently
    used images out (:mod:`wsl_gym.scoring.civ_store`). ``seed_rows``: how the seed's
    kernel rows of the stream, val and test splits are kept, ``"int16"`` (the default: one
    scale per row, 60% of the seed cache's bytes; val and test mAP within 2.1e-4 of
    ``"float32"`` on ``large-shift``, docs/caches.md) or ``"float32"``. ``device``: where
    CIV's feature extractor, the kernel rows and the detector's products over many frames
    run (``"cpu"``, or ``"cuda"`` where torch has a GPU; results move in the last bits
    across devices). ``observation``: ``"v0"`` (11 entries), ``"v1"`` (those and 7 of
    class coverage, novelty and pace) or ``"v2"`` (v1's and 2 of the budget's size), what
    the ids ``-v0``, ``-v1`` and ``-v2`` set. ``detector``, ``civ``: their configs (or
    dicts of their fields, as JSON settings give them).
    """

    budget: int = 20
    budgets: tuple[int, ...] | None = None
    label_cost: float = 0.1
    reward_scale: float = 100.0
    pseudo_label: Literal["positives", "all"] = "positives"
    retrain_every: int = 50
    window: int | None = None
    stream_range: tuple[int, int] | None = None
    score_threshold: float = DETECTION_THRESHOLD
    seed: int = 0
    cross_validate: bool = True
    allow_pseudo_label: bool = True
    report_test: bool = True
    civ_rows_on_disk: bool = True
    seed_rows: Literal["float32", "int16"] = SEED_ROWS
    device: str = "cpu"
    observation: Literal["v0", "v1", "v2"] = "v0"
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    civ: CIVConfig = field(default_factory=CIVConfig)

    def __post_init__(self) -> None:
        if self.budget < 0:
            raise ValueError(f"budget must be >= 0 (found {self.budget})")
        if self.budgets is not None:
            object.__setattr__(self, "budgets", tuple(self.budgets))  # JSON gives a list
            if not self.budgets or not all(isinstance(b, Integral) and not isinstance(b, bool)
                                           and b >= 0 for b in self.budgets):
                raise ValueError(f"budgets must be integers >= 0, at least one (found "
                                 f"{self.budgets})")
        if self.retrain_every < 1:
            raise ValueError(f"retrain_every must be >= 1 (found {self.retrain_every})")
        if self.pseudo_label not in ("positives", "all"):
            raise ValueError(f"pseudo_label must be 'positives' or 'all' "
                             f"(found {self.pseudo_label!r})")
        if self.window is not None and self.window < 1:
            raise ValueError(f"window must be >= 1 or None (found {self.window})")
        if self.stream_range is not None and not (
                len(self.stream_range) == 2 and 0 <= self.stream_range[0] < self.stream_range[1]):
            raise ValueError(f"stream_range must be (start, stop) with 0 <= start < stop "
                             f"(found {self.stream_range})")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {sorted(OBSERVATIONS)} "
                             f"(found {self.observation!r})")
        if self.seed_rows not in BANK_ROWS:
            raise ValueError(f"seed_rows must be one of {BANK_ROWS} (found {self.seed_rows!r})")
        checked_device(self.device)


@dataclass(frozen=True)
class StreamPool:
    """Read-only view of the whole stream for pool-based baselines: ``image_features:
    (N, F)`` float32 (global image descriptors), ``seed_max_scores: (N,)`` (the seed
    model's top detection score per frame), ``frame_ids``."""

    image_features: np.ndarray
    seed_max_scores: np.ndarray
    frame_ids: tuple[str, ...]


EPISODE_SETTINGS = ("budget", "pseudo_label", "cross_validate", "allow_pseudo_label")
"""Settings that ``reset(options=...)`` may override for one episode."""

OBSERVATION_NAMES = (
    "max_score", "mean_top5_score", "n_confident", "class_entropy", "civ_score",
    "civ_passed", "al_candidate", "novelty", "since_last_query", "budget_left", "progress",
)
V1_NAMES = ("top_class_labels", "top5_class_labels", "classes_covered", "novelty_added",
            "last_gain", "budget_pace", "to_retrain")
"""The entries ``observation="v1"`` adds after v0's (see :class:`StreamLabelingEnv`)."""
V2_NAMES = ("budget_size", "queries_left")
"""The entries ``observation="v2"`` adds after v1's."""
_V0_LOW = [-2, -2, 0, 0, 0, 0, 0, 0, 0, 0, 0]
_V0_HIGH = [2, 2, 1, 1, 2, 1, 1, 1, 1, 1, 1]
_V1_LOW, _V1_HIGH = _V0_LOW + [0, 0, 0, 0, -1, -1, 0], _V0_HIGH + [1] * len(V1_NAMES)
OBSERVATIONS = {
    "v0": (np.array(_V0_LOW, np.float32), np.array(_V0_HIGH, np.float32)),
    "v1": (np.array(_V1_LOW, np.float32), np.array(_V1_HIGH, np.float32)),
    "v2": (np.array(_V1_LOW + [0] * len(V2_NAMES), np.float32),
           np.array(_V1_HIGH + [1] * len(V2_NAMES), np.float32)),
}
"""``observation`` setting -> the observation's (low, high) bounds."""
MAX_CONFIDENT = 10
LABELS_SCALE = 10
"""v1's label counts are divided by this (and clipped to 1): 10 labels of a class count as
plenty at the budgets of the paper (5-80 queries)."""
GAIN_SCALE = 10
"""v1's ``last_gain`` is the mAP gain times this, clipped to [-1, 1] (0.1 mAP is large)."""
BUDGET_SCALE = 100
"""v2's budget entries are query counts divided by this (and clipped to 1): the paper's
budgets are 5-80 queries."""
RENDER_WIDTH = 480
"""``render`` upscales frames narrower than this to exactly this width (bilinear)."""
RENDER_DETECTIONS = 5
"""``render`` draws at most this many confident detections, best first."""


class StreamLabelingEnv(gym.Env):
    """One pass over a robot's table-top stream; per frame: skip, query or pseudo-label.

    The detector behind it is the paper's (FALKON + Minibootstrap + RLS refinement on
    frozen RoI features), reset to the seed model (fitted on the labeled handheld split)
    at every episode.

    **Action space** ``Discrete(3)``, see :class:`Action`. A query with no budget left is
    treated as a skip and flagged ``info["invalid_action"] = True``; ``action_masks()``
    hides it (sb3-contrib's MaskablePPO convention). So is a pseudo-label when
    ``allow_pseudo_label`` is off. An action outside the space raises.

    **Observation** ``Box(11,)`` float32, all from what the robot knows at that moment:

    ====  ==================  =========================================================
    idx   name                meaning (bounds)
    ====  ==================  =========================================================
    0     max_score           top detection score of the frame (clipped to [-2, 2])
    1     mean_top5_score     mean of its 5 best detection scores ([-2, 2])
    2     n_confident         detections >= score_threshold, / 10, clipped ([0, 1])
    3     class_entropy       entropy of the classes of its 5 best detections / log 5
    4     civ_score           CIV score of the confident detections ([0, 2]; 0 if none)
    5     civ_passed          1 if there are confident detections and all pass CIV
    6     al_candidate        1 if no detection reaches score_threshold
    7     novelty             1 - max cosine similarity of the frame's image feature to
                              the frames queried so far (1 before the first query)
    8     since_last_query    frames since the last query / episode length ([0, 1])
    9     budget_left         budget left / budget (0 with a zero budget)
    10    progress            frames seen / episode length
    ====  ==================  =========================================================

    **Observation v1** (``observation="v1"``, the ``-v1`` ids) ``Box(18,)``: v0's 11, then
    what the labels added so far cover (queried boxes are the human's; pseudo-labels the
    detector's own confident detections, their classes its own):

    ====  ==================  =========================================================
    11    top_class_labels    labels added so far of the class of the frame's best
                              detection, / 10, clipped ([0, 1]; 0 without detections)
    12    top5_class_labels   the same, averaged over its 5 best detections' classes
    13    classes_covered     classes with at least one added label / classes
    14    novelty_added       1 - max cosine similarity of the frame's image feature to
                              every frame added so far, queried or pseudo-labeled (1
                              before the first)
    15    last_gain           the last retrain's val mAP gain x 10, clipped ([-1, 1]; 0
                              before the first retrain)
    16    budget_pace         budget used / budget - progress: > 0 ahead of an even
                              pace ([-1, 1]; 0 with a zero budget)
    17    to_retrain          frames left before the next retrain / retrain_every
    ====  ==================  =========================================================

    **Observation v2** (``observation="v2"``, the ``-v2`` ids) ``Box(20,)``: v1's 18, then
    the budget's size, which v0 and v1 show only as shares (for an agent over ``budgets``):

    ====  ==================  =========================================================
    18    budget_size         this episode's budget / 100, clipped ([0, 1])
    19    queries_left        queries left / 100, clipped ([0, 1])
    ====  ==================  =========================================================

    **Reward** at each retrain (every ``retrain_every`` frames and at the episode's end,
    when something was added since the last one): ``reward_scale * (mAP_val after -
    mAP_val before)``; ``- label_cost`` at each query. Over an episode the rewards sum to
    ``reward_scale * (final val mAP - seed val mAP) - label_cost * queries``.

    **reset options**: ``start`` (first frame of the window; drawn from the episode seed when
    absent) and any of :data:`EPISODE_SETTINGS` (``budget``, ``pseudo_label``,
    ``cross_validate``, ``allow_pseudo_label``), which override the config for that
    episode only, so one env (whose feature banks are large) serves a whole benchmark.

    **Episode end**: ``terminated`` after the last frame of the stream (or window); the
    env never truncates (wrap it in ``TimeLimit`` for that).

    **CIV** (:mod:`wsl_gym.scoring.civ`) checks each confident detection by pasting the
    pixels of its region proposal (the box its score was computed on, before box
    refinement): the stitched images then depend only on the frame's fixed proposals and
    are cached on disk across model updates and episodes.

    **Rendering** (``render_mode="rgb_array"``): the frame, upscaled to >= 480 px wide,
    with its 5 best detections >= ``score_threshold``, under a dark caption band: the frame
    index, the CIV verdict, the last action and the budget spent (:meth:`render`).

    **info** every step (and at reset): ``action_mask`` (``action_masks()`` for the
    next step, Gymnasium's convention, so that vector envs need no extra call),
    ``frame_index``, ``map_val``, ``queries_used``, ``budget_left``,
    ``pseudo_labeled``, ``ap_gain`` (the mAP part of this step's reward, unscaled),
    ``invalid_action``, ``civ_passed``, and diagnostics an agent must not use (they read
    the hidden ground truth), all counted over the pseudo-labels so far:
    ``pseudo_negatives`` (background RoIs added as negatives), ``pseudo_negatives_on_objects``
    (those with IoU >= 0.5 with a hidden object: the SS baseline's false negatives),
    ``pseudo_negatives_near_objects`` (those on part of one, 0.1 <= IoU < 0.5),
    ``pseudo_boxes`` (positives added), ``pseudo_boxes_correct`` (those with IoU > 0.5
    with a hidden object of their class: precision = correct / boxes) and
    ``pseudo_objects`` (the objects in the pseudo-labeled frames: recall = correct /
    objects); at the end also ``map_test`` and ``test_errors`` (the kinds of the final
    model's top test detections, :mod:`wsl_gym.metrics.errors`) unless ``report_test``
    is off. (How much of CIV's work the caches served is :attr:`civ_counts`: not in
    ``info``, which depends on the seed and actions only.)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, scenario: str | Path = "large-shift", render_mode: str | None = None,
                 **overrides: Any) -> None:
        names = {f.name for f in fields(StreamLabelingConfig)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown StreamLabelingEnv settings {unknown}; the settings are "
                            f"{sorted(names)}")
        for name, cls in (("detector", DetectorConfig), ("civ", CIVConfig)):
            if isinstance(overrides.get(name), dict):
                overrides[name] = cls(**overrides[name])
        self.config = replace(StreamLabelingConfig(), **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array' (found {render_mode!r})")
        self.render_mode = render_mode
        self.scenario_arg = scenario
        self._load()
        self.action_space = spaces.Discrete(len(Action))
        self._low, self._high = OBSERVATIONS[self.config.observation]
        self.observation_space = spaces.Box(self._low, self._high, dtype=np.float32)

    def _load(self) -> None:
        cfg = self.config
        assets = load_assets(self.scenario_arg, replace(cfg.detector, seed=cfg.seed))
        self.scenario = assets.scenario
        self.seed_detector = assets.seed
        self.seed_cache = assets.cache
        self._assets = assets
        self._stream, self._val = (assets.bank(s, cfg.device, cfg.seed_rows)
                                   for s in ("stream", "val"))
        self._image_features = np.asarray(assets.features["stream"].image_features,
                                          dtype=np.float32)
        self._seed_map_val = self.seed_detector.evaluate(self._val).map
        self._range = self.config.stream_range or (0, len(self._stream))
        if self._range[1] > len(self._stream):
            raise ValueError(f"stream_range {self._range} goes past the stream's "
                             f"{len(self._stream)} frames")
        self._made: dict[str, Any] = {}  # the test bank, CIV and the pool, made on first use
        self.detector = None
        self._episode = self.config
        # the seed's detections of stream frames, the same in every episode (until its
        # first retrain); then those of the current model, for its retrain interval
        self._seed_detections: dict[int, Detections] = {}
        self._model_detections: dict[int, Detections] = {}

    @property
    def _test(self) -> FrameBank:
        """The test split's bank, made on first use: an env that never reports test mAP
        (``report_test=False``) never computes the seed's test rows."""
        if "test" not in self._made:
            self._made["test"] = self._assets.bank("test", self.config.device,
                                                   self.config.seed_rows)
        return self._made["test"]

    @property
    def civ(self) -> CrossImageValidator:
        """The CIV validator (its feature extractor is loaded on first use)."""
        if "civ" not in self._made:
            from wsl_gym.features.extractor import FeatureExtractor

            self._made["civ"] = CrossImageValidator(
                FeatureExtractor(device=self.config.device), self.scenario.labeled,
                replace(self.config.civ, threshold=self.config.score_threshold),
                self.scenario.root / "features" / "civ", self.config.civ_rows_on_disk,
                root=self.scenario.root)
        return self._made["civ"]

    # --- episode ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        lo, hi = self._range
        n = hi - lo
        length = n if self.config.window is None else min(self.config.window, n)
        options = options or {}
        if "start" in options:
            start = int(options["start"])
            if not lo <= start <= hi - length:
                raise ValueError(f"options['start'] must be in [{lo}, {hi - length}] "
                                 f"(found {start})")
        else:
            start = lo + int(self.np_random.integers(0, n - length + 1))
        unknown = sorted(set(options) - {"start", *EPISODE_SETTINGS})
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; known: "
                             f"{['start', *EPISODE_SETTINGS]}")
        episode = {k: options[k] for k in EPISODE_SETTINGS if k in options}
        if self.config.budgets is not None and "budget" not in options:
            episode["budget"] = int(self.np_random.choice(self.config.budgets))
        self._episode = replace(self.config, **episode)
        self._frames = np.arange(start, start + length)
        self._t = 0
        self.detector = self.seed_detector.copy()
        self._retrained = False
        self._model_detections = {}
        self._map_val = self._seed_map_val
        self._queries = 0
        self._pseudo = 0
        self._negatives = self._negatives_on_objects = self._negatives_near_objects = 0
        self._pseudo_boxes = self._pseudo_boxes_correct = self._pseudo_objects = 0
        self._pending = False
        self._last_query = -1
        # image features of the queried frames and their norms, for the novelty entry
        self._queried_features = np.zeros((0, self._image_features.shape[1]), np.float32)
        self._queried_norms = np.zeros(0, np.float32)
        # v1: labels added per class, the frames added (queried or pseudo-labeled), last gain
        self._class_labels = np.zeros(len(self.scenario.class_names), np.int64)
        self._added_frames: list[int] = []
        self._added_norms: list[float] = []
        self._last_gain = 0.0
        self._last_action: int | None = None
        self._observe()
        return self._obs.copy(), self._info(0.0, False)

    def _observe(self) -> None:
        """Detections, CIV and the observation of the current frame."""
        i = int(self._frames[self._t])
        det = self._frame_detections(self._t)
        self._detections = det
        thr = self.config.score_threshold
        confident = det.scores >= thr
        if confident.any() and self._episode.cross_validate:
            # CIV crops each detection's proposal (the pixels the classifier scored), so
            # the stitched images do not move with the refiner and stay cached
            proposals = replace(det, boxes=self._stream.proposals(i)[0][det.rois])
            civ = self.civ.validate(self.detector, i, self._stream.frames[i], proposals)
            civ_score, civ_passed = civ.score, float(civ.passed)
        else:
            civ_score, civ_passed = 0.0, 0.0
        top = det.scores[:5]
        counts = np.bincount(det.labels[:5], minlength=1).astype(np.float64)
        p = counts[counts > 0] / max(counts.sum(), 1)
        entropy = float(-(p * np.log(p)).sum() / np.log(5)) if len(p) else 0.0
        length = len(self._frames)
        x = self._image_features[i]
        novelty = _novelty(self._queried_features, self._queried_norms, x)
        since = self._t - self._last_query if self._last_query >= 0 else self._t
        budget = self._episode.budget
        obs = [
            top[0] if len(top) else -2.0, top.mean() if len(top) else -2.0,
            confident.sum() / MAX_CONFIDENT, entropy, civ_score, civ_passed,
            float(not confident.any()), novelty, since / length,
            (budget - self._queries) / budget if budget else 0.0, self._t / length,
        ]
        if self.config.observation in ("v1", "v2"):
            obs += self._coverage_entries(det, x)
        if self.config.observation == "v2":
            obs += [budget / BUDGET_SCALE, (budget - self._queries) / BUDGET_SCALE]
        self._obs = np.clip(np.array(obs, dtype=np.float32), self._low, self._high)

    def _coverage_entries(self, det: Detections, x: np.ndarray) -> list[float]:
        """v1's entries 11-17 of the current frame (detections ``det``, image feature ``x``)."""
        labels = self._class_labels[det.labels[:5]] / LABELS_SCALE
        novelty = _novelty(self._image_features[self._added_frames],
                           np.array(self._added_norms, np.float32), x)
        budget, length, every = self._episode.budget, len(self._frames), self.config.retrain_every
        pace = self._queries / budget - self._t / length if budget else 0.0
        next_retrain = min(length, (self._t // every + 1) * every)
        return [min(labels[0], 1.0) if len(labels) else 0.0,
                float(np.minimum(labels, 1.0).mean()) if len(labels) else 0.0,
                float((self._class_labels > 0).mean()), novelty,
                GAIN_SCALE * self._last_gain, pace, (next_retrain - self._t) / every]

    def _frame_detections(self, t: int) -> Detections:
        """The current model's detections of the episode's frame ``t``. The model changes
        only at a retrain, so the frames up to the next possible one are predicted in one
        batch (the same bits as one by one: :func:`~wsl_gym.detector.rows.rows_matmul`)."""
        known = self._model_detections if self._retrained else self._seed_detections
        i = int(self._frames[t])
        if i not in known:
            every = self.config.retrain_every
            ahead = self._frames[t:min(len(self._frames), (t // every + 1) * every)]
            todo = np.array([j for j in ahead if j not in known], dtype=np.int64)
            known.update(zip(todo.tolist(), self.detector.predict_many(self._stream, todo),
                             strict=True))
        return known[i]

    @property
    def budget(self) -> int:
        """This episode's query budget (``options["budget"]`` of ``reset``, else
        ``config.budget``)."""
        return self._episode.budget

    @property
    def civ_counts(self) -> tuple[int, int]:
        """``(trials, extractions)``: the CIV trials this env has scored since it was made
        and the stitched images it extracted for them (the others came from the caches);
        ``(0, 0)`` before CIV's first use."""
        civ = self._made.get("civ")
        return (civ.trials, civ.extractions) if civ else (0, 0)

    def action_masks(self) -> np.ndarray:
        """Valid actions now, ``(3,)`` bool: query is hidden once the budget is spent,
        pseudo-label when ``allow_pseudo_label`` is off."""
        return np.array([True, self._queries < self._episode.budget,
                         self._episode.allow_pseudo_label])

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        retrained = self._act(action)
        new_map = self.detector.evaluate(self._val).map if retrained else None
        test = self.detector.predict_stacked(self._test) if self._wants_test_report() else None
        return self._finish(new_map, test)

    # step in three parts, so that a vector env can score several models' val (and test)
    # frames in one product between them: act, [val mAP, test detections], finish

    def _act(self, action) -> bool:
        """Apply ``action`` to the current frame and move to the next; retrain when due.
        Returns whether it retrained (the step then needs the new val mAP)."""
        if self.detector is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= len(self._frames):
            raise RuntimeError("the episode is over; call reset()")
        action = self._check_action(action)
        cfg = self.config
        i = int(self._frames[self._t])
        self._step_cost, self._step_invalid = 0.0, False
        if not self.action_masks()[action]:
            action, self._step_invalid = Action.SKIP, True
        if action == Action.QUERY:
            examples = self._stream.ground_truth(i)
            self.detector.add(examples)
            self._count_added(i, examples.positive_labels)
            self._queries += 1
            self._last_query = self._t
            x = self._image_features[i]
            self._queried_features = np.concatenate([self._queried_features, x[None]])
            self._queried_norms = np.append(self._queried_norms, np.linalg.norm(x))
            self._pending = True
            self._step_cost = cfg.label_cost
        elif action == Action.PSEUDO_LABEL:
            examples = self._stream.pseudo(i, self._detections, cfg.score_threshold)
            if len(examples.positive_labels):
                self.detector.add(examples, mode=self._episode.pseudo_label)
                self._count_added(i, examples.positive_labels)
                self._pseudo += 1
                self._pending = True
                self._count_pseudo_label_quality(i)
        self._last_action = int(action)
        self._t += 1
        if self._pending and (self._t == len(self._frames) or self._t % cfg.retrain_every == 0):
            self.detector.retrain()
            self._retrained, self._model_detections = True, {}
            self._pending = False
            return True
        return False

    def _count_added(self, i: int, labels: np.ndarray) -> None:
        """v1's record of frame ``i`` added with boxes of classes ``labels``."""
        self._class_labels += np.bincount(labels, minlength=len(self._class_labels))
        self._added_frames.append(i)
        self._added_norms.append(np.linalg.norm(self._image_features[i]))

    def _wants_test_report(self) -> bool:
        return self._t == len(self._frames) and self.config.report_test

    def _finish(self, new_map: float | None, test: StackedBoxes | None
                ) -> tuple[np.ndarray, float, bool, bool, dict]:
        """The rest of :meth:`step`, given the val mAP of this step's retrain (``None``
        without one) and, at the end of an episode that reports it, the final model's
        test detections."""
        gain = 0.0
        if new_map is not None:
            gain, self._map_val = new_map - self._map_val, new_map
            self._last_gain = gain
        reward = -self._step_cost + self.config.reward_scale * gain
        info = self._info(gain, self._step_invalid)
        terminated = self._t == len(self._frames)
        if not terminated:
            self._observe()
        elif test is not None:
            gt = self._test.annotations
            info.update(map_test=evaluate_stacked(test, gt).map,
                        test_errors=stacked_top_detection_errors(test, gt))
        return self._obs.copy(), float(reward), terminated, False, info

    def _count_pseudo_label_quality(self, i: int) -> None:
        """Diagnostics (never observed) of frame ``i``'s pseudo-label against its hidden
        ground truth: positives on an object of their class (IoU > 0.5), the frame's
        objects, and negatives lying on an object (IoU >= 0.5), the SS baseline's harm, or on
        part of one (0.1 <= IoU < 0.5)."""
        frame = self._stream.frames[i]
        d = self._detections
        confident = d.scores >= self.config.score_threshold
        self._pseudo_boxes += int(confident.sum())
        self._pseudo_objects += len(frame.boxes)
        added = self.detector.last_added_negatives_
        self._negatives += len(added)
        if not len(frame.boxes):
            return
        iou = box_iou(d.boxes[confident], frame.boxes)
        same = d.labels[confident][:, None] == frame.labels[None, :]
        self._pseudo_boxes_correct += int(((iou > 0.5) & same).any(1).sum())
        if len(added):
            iou = box_iou(self._stream.proposals(i)[0][added], frame.boxes).max(1)
            self._negatives_on_objects += int((iou >= 0.5).sum())
            self._negatives_near_objects += int(((iou >= 0.1) & (iou < 0.5)).sum())

    def _check_action(self, action) -> Action:
        a = np.asarray(action)
        if a.shape not in ((), (1,)) or a.dtype.kind not in "iu":
            raise ValueError(f"action must be an integer in {{0, 1, 2}} (found {action!r} "
                             f"of dtype {a.dtype})")
        value = int(a.reshape(-1)[0])
        if not self.action_space.contains(value):
            raise ValueError(f"action {value} is outside Discrete(3): 0 skip, 1 query, "
                             f"2 pseudo-label")
        return Action(value)

    def _info(self, gain: float, invalid: bool) -> dict:
        t = min(self._t, len(self._frames) - 1)
        return {
            "action_mask": self.action_masks(),
            "frame_index": int(self._frames[t]),
            "map_val": float(self._map_val),
            "queries_used": self._queries,
            "budget_left": self._episode.budget - self._queries,
            "pseudo_labeled": self._pseudo,
            "ap_gain": float(gain),
            "invalid_action": invalid,
            "civ_passed": bool(self._obs[5]),
            "pseudo_negatives": self._negatives,
            "pseudo_negatives_on_objects": self._negatives_on_objects,
            "pseudo_negatives_near_objects": self._negatives_near_objects,
            "pseudo_boxes": self._pseudo_boxes,
            "pseudo_boxes_correct": self._pseudo_boxes_correct,
            "pseudo_objects": self._pseudo_objects,
        }

    # --- views ------------------------------------------------------------------------

    def pool(self) -> StreamPool:
        """The whole stream for pool-based baselines (stream-based agents never use it)."""
        if "pool" not in self._made:
            scores = np.array([self.seed_detector.scores(self._stream, i).max()
                               for i in range(len(self._stream))], dtype=np.float32)
            feats = self._image_features.copy()
            feats.flags.writeable = False
            scores.flags.writeable = False
            self._made["pool"] = StreamPool(feats, scores,
                                            tuple(f.frame_id for f in self.scenario.stream))
        return self._made["pool"]

    def render(self) -> np.ndarray | None:
        """The current frame (the one the next action applies to) as RGB uint8 ``(H, W,
        3)``: upscaled to :data:`RENDER_WIDTH` px wide when narrower, its
        :data:`RENDER_DETECTIONS` best detections >= ``score_threshold`` drawn, under a
        dark caption band: frame index, step, budget spent, the last action, the number
        of confident detections and the CIV verdict and score
        (:mod:`wsl_gym.envs.rendering`). ``None`` unless ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array":
            return None
        if self.detector is None:
            raise RuntimeError("call reset() before render()")
        from wsl_gym.envs import rendering as r

        t = min(self._t, len(self._frames) - 1)
        i = int(self._frames[t])
        d = self._detections
        confident = np.flatnonzero(d.scores >= self.config.score_threshold)
        keep = confident[:RENDER_DETECTIONS]
        last = "-" if self._last_action is None else Action(self._last_action).name.lower()
        if not len(keep):
            verdict = ("no confident detection", r.CAPTION_TEXT)
        elif not self._episode.cross_validate:
            verdict = ("CIV off", r.CAPTION_TEXT)
        elif self._obs[5]:
            verdict = (f"CIV pass ({self._obs[4]:.2f})", r.PASS_COLOUR)
        else:
            verdict = (f"CIV fail ({self._obs[4]:.2f})", r.FAIL_COLOUR)
        caption = [
            [(f"frame {i}   step {t + 1}/{len(self._frames)}   budget {self._queries}/"
              f"{self._episode.budget}   last: {last}", r.CAPTION_TEXT)],
            [(f"{len(confident)} confident   ", r.CAPTION_TEXT), verdict],
        ]
        return r.draw_frame(read_image(self._stream.frames[i].image_path), d.boxes[keep],
                            d.labels[keep], d.scores[keep], tuple(self.scenario.class_names),
                            caption, RENDER_WIDTH)

    def _sibling(self) -> StreamLabelingEnv:
        """Another env over this one's loaded scenario, banks, seed and CIV caches (a vector
        env's members), with its own episodes and random generator; reset it first."""
        new = object.__new__(type(self))  # copy.copy would go through __setstate__: reload
        vars(new).update(vars(self))  # shares the loaded state, seed detections and _made
        new.detector, new._np_random, new._model_detections = None, None, {}
        return new

    # --- pickling: the heavy, derived state is rebuilt from the disk caches -----------

    def __getstate__(self) -> dict:
        state = {k: v for k, v in vars(self).items()
                 if k not in ("_assets", "_stream", "_val", "_made", "seed_detector",
                              "scenario", "_image_features", "_seed_detections",
                              "_model_detections")}
        return state

    def __setstate__(self, state: dict) -> None:
        detector = state.pop("detector")
        episode = {k: state.pop(k) for k in list(state) if k in _EPISODE_KEYS}
        vars(self).update(state)
        self._load()
        if detector is not None:
            # the episode's detector must use the reloaded seed's basis (same numbers)
            detector.basis_ = self.seed_detector.basis_
            self.detector = detector
            vars(self).update(episode)


def _novelty(features: np.ndarray, norms: np.ndarray, x: np.ndarray) -> float:
    """1 - the largest cosine similarity of ``x`` to the rows of ``features: (n, F)``
    (``norms``: theirs); 1 when there are none."""
    if not len(features):
        return 1.0
    return 1.0 - float((features @ x / (norms * np.linalg.norm(x) + 1e-12)).max())


_EPISODE_KEYS = ("_episode", "_frames", "_t", "_map_val", "_queries", "_pseudo", "_negatives",
                 "_negatives_on_objects", "_negatives_near_objects", "_pseudo_boxes",
                 "_pseudo_boxes_correct", "_pseudo_objects", "_pending",
                 "_last_query", "_queried_features", "_queried_norms", "_last_action",
                 "_detections", "_obs", "_retrained", "_class_labels", "_added_frames",
                 "_added_norms", "_last_gain")
