"""Does a model trained on handheld frames make the paper's mistake on the table top?

For each ``--shift`` value, renders a reduced large-shift world (600 labeled, 500 stream,
40 val, 200 test frames) into a temp folder, prepares its features and fits a *stand-in*
classifier (one-vs-all Nystrom kernel ridge, sigma 30, lambda 1e-5, 1,000 centres, ground
truth boxes as positives, 5 background RoIs per labeled frame as negatives; not the
paper's FALKON + Minibootstrap detector, which a later issue adds). Prints the seed's
test mAP, an oracle's (seed data + every stream frame with its ground truth), and on the
stream the share of frames with a detection above a score threshold and how precise
those detections are. The paper's regime: a decent seed whose confident detections are
precise but find few of the objects (false negatives, not garbage boxes).

    python benchmarks/shift_regime.py --shift 0.5 1.0
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from wsl_gym.data import load_scenario
from wsl_gym.data.boxes import batched_nms, box_iou
from wsl_gym.data.synthetic import get_preset, make_scenario
from wsl_gym.data.synthetic.presets import ALL_VIEWS, HandheldPart, SplitSpec, TabletopPart
from wsl_gym.features.cache import load_features, prepare_features
from wsl_gym.metrics import evaluate_detections

SIGMA, PENALTY, CENTRES, NEGATIVES = 30.0, 1e-5, 1000, 5


def reduced_world(shift: float):
    return replace(get_preset("large-shift", shift=shift), name=f"shift-{shift}", splits={
        "labeled": SplitSpec((HandheldPart(2, 25, ALL_VIEWS),)),
        "stream": SplitSpec((TabletopPart(5, 100, ("white",)),)),
        "val": SplitSpec((TabletopPart(2, 20, ("pois",), frame_step=5),)),
        "test": SplitSpec((TabletopPart(10, 20, ("pois",), frame_step=5),)),
    })


class FalkonMinibootstrap:
    """The paper's recipe: one FALKON per class trained with Minibootstrap (the paper's
    constants) on ground-truth positives and background RoIs of IoU < 0.3 (all of them are
    candidates; Minibootstrap looks at 10 batches of 2,000)."""

    def __init__(self, n_classes: int, rng: np.random.Generator) -> None:
        self.n_classes, self.rng = n_classes, rng

    def fit(self, x: np.ndarray, y: np.ndarray) -> FalkonMinibootstrap:
        from wsl_gym.detector import Falkon
        from wsl_gym.detector.minibootstrap import minibootstrap

        self.mu = x.mean(0)
        self.scale = 20 / np.linalg.norm(x - self.mu, axis=1).mean()
        xn = self.normalise(x)
        negatives = xn[y < 0]
        self.models = []
        for c in range(self.n_classes):
            seed = int(self.rng.integers(2**31))

            def fit(a, b, seed=seed):
                return Falkon(SIGMA, penalty=PENALTY, n_centers=CENTRES, maxiter=20,
                              seed=seed).fit(a, b)

            model, _ = minibootstrap(xn[y == c], negatives, fit, lambda m, a: m.predict(a),
                                     self.rng)
            self.models.append(model)
        return self

    def normalise(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) - self.mu) * self.scale

    def scores(self, x: np.ndarray) -> np.ndarray:
        xn = self.normalise(x)
        return np.stack([m.predict(xn) for m in self.models], axis=1)

    def detect(self, feats, n: int) -> list[dict]:
        return _detect(self.scores, feats, n, self.n_classes)


def _detect(scores_of, feats, n: int, n_classes: int) -> list[dict]:
    """Per-class NMS 0.3 over every proposal's class scores, at most 100 detections."""
    out = []
    for i in range(n):
        boxes, _, x = feats.proposals(i)
        scores = scores_of(x)
        b = np.repeat(boxes, n_classes, 0)
        s = scores.reshape(-1)
        lab = np.tile(np.arange(n_classes), len(boxes))
        keep = batched_nms(b, s, lab, 0.3)[:100]
        out.append({"boxes": b[keep], "scores": s[keep], "labels": lab[keep]})
    return out


class StandIn:
    """One-vs-all Nystrom kernel ridge on normalised RoI features (±1 targets)."""

    def __init__(self, n_classes: int, rng: np.random.Generator) -> None:
        self.n_classes, self.rng = n_classes, rng

    def _kernel(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T
        return np.exp(-np.maximum(d, 0) / (2 * SIGMA**2))

    def fit(self, x: np.ndarray, y: np.ndarray) -> StandIn:
        self.mu = x.mean(0)
        self.scale = 20 / np.linalg.norm(x - self.mu, axis=1).mean()
        xn = self.normalise(x)
        self.centres = xn[self.rng.choice(len(xn), min(CENTRES, len(xn)), replace=False)]
        targets = -np.ones((len(y), self.n_classes))
        targets[np.flatnonzero(y >= 0), y[y >= 0]] = 1
        w, v = np.linalg.eigh(self._kernel(self.centres, self.centres).astype(np.float64))
        keep = w > 1e-10 * w.max()
        root = v[:, keep] / np.sqrt(w[keep])  # K_MM^(-1/2) on its numerical range
        z = self._kernel(xn, self.centres).astype(np.float64) @ root
        beta = np.linalg.solve(z.T @ z + PENALTY * len(xn) * np.eye(z.shape[1]), z.T @ targets)
        self.alpha = root @ beta
        return self

    def normalise(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) - self.mu) * self.scale

    def detect(self, feats, n: int) -> list[dict]:
        return _detect(lambda x: self._kernel(self.normalise(x), self.centres) @ self.alpha,
                       feats, n, self.n_classes)


def examples(scenario, feats, split: str, rng: np.random.Generator, negatives: int):
    xs, ys = [], []
    for i, frame in enumerate(scenario.splits[split]):
        keep = ~frame.difficult
        xs.append(np.asarray(feats[split].gt(i), np.float32)[keep])
        ys.append(frame.labels[keep])
        boxes, _, x = feats[split].proposals(i)
        iou = box_iou(boxes, frame.boxes).max(1) if len(frame.boxes) else np.zeros(len(boxes))
        background = np.flatnonzero(iou < 0.3)
        pick = rng.choice(background, min(negatives, len(background)), replace=False)
        xs.append(np.asarray(x[pick], np.float32))
        ys.append(np.full(len(pick), -1))
    return np.concatenate(xs), np.concatenate(ys)


def stream_precision(scenario, detections, threshold: float) -> tuple[float, int, int, float]:
    """Share of frames with a detection >= threshold, correct and false such detections,
    and the share of stream objects they find."""
    correct = false = frames = 0
    total = sum(len(f.boxes) for f in scenario.stream)
    for frame, d in zip(scenario.stream, detections, strict=True):
        sel = d["scores"] >= threshold
        frames += bool(sel.any())
        for box, label in zip(d["boxes"][sel], d["labels"][sel], strict=True):
            same = frame.labels == label
            hit = same.any() and box_iou(box[None], frame.boxes[same]).max() > 0.5
            correct += hit
            false += not hit
    return frames / len(scenario.stream), correct, false, correct / max(total, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shift", type=float, nargs="+", default=[0.5, 1.0])
    parser.add_argument("--out", type=Path, default=None, help="keep the worlds here")
    parser.add_argument("--classifier", choices=["standin", "falkon"], default="standin",
                        help="standin: ridge with 5 negatives per frame; falkon: FALKON + "
                        "Minibootstrap over up to 40 background RoIs per frame")
    args = parser.parse_args()
    torch.set_num_threads(2)
    base = args.out or Path(tempfile.mkdtemp(prefix="shift-regime-"))
    for shift in args.shift:
        root = make_scenario(reduced_world(shift), base / f"shift-{shift}", seed=0)
        scenario = load_scenario(root)
        prepare_features(scenario)
        feats = load_features(scenario)
        rng = np.random.default_rng(0)
        learner = StandIn if args.classifier == "standin" else FalkonMinibootstrap
        n_neg = NEGATIVES if args.classifier == "standin" else 40
        x, y = examples(scenario, feats, "labeled", rng, n_neg)
        seed = learner(len(scenario.class_names), rng).fit(x, y)
        seed_map = evaluate_detections(seed.detect(feats["test"], len(scenario.test)),
                                       scenario.annotations("test")).map
        x2, y2 = examples(scenario, feats, "stream", rng, n_neg)
        oracle = learner(len(scenario.class_names), rng).fit(np.concatenate([x, x2]),
                                                             np.concatenate([y, y2]))
        oracle_map = evaluate_detections(oracle.detect(feats["test"], len(scenario.test)),
                                         scenario.annotations("test")).map
        stream = seed.detect(feats["stream"], len(scenario.stream))
        top = np.array([d["scores"].max() for d in stream])
        print(f"shift {shift}: seed test mAP {seed_map:.3f}, oracle {oracle_map:.3f}; "
              f"median top score on a stream frame {np.median(top):+.2f}")
        for t in (0.5, 0.0, -0.2):
            share, ok, bad, found = stream_precision(scenario, stream, t)
            print(f"  score >= {t:+.1f}: {share:.0%} of stream frames, {ok} correct / {bad} "
                  f"false detections, {found:.0%} of stream objects found")


if __name__ == "__main__":
    main()
