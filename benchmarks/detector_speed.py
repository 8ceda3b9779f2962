"""Time the on-line detector on a prepared scenario (default ``scenarios/large-shift``).

Figures and goals (issue 4), each with the ratio to a reference timed in the same run:

- seed fit on the labeled split (goal <= 10 s); reference: one plain ``Falkon.fit`` on the
  seed's final training set with the same centres (what a single refit costs);
- ``add`` of one queried stream frame + ``retrain`` (goal <= 30 ms, what a query costs the
  environment), and of 50 frames; reference: a refit from scratch with the same centres on
  the same rows (``Falkon.fit``, Gram route);
- ``predict`` of one frame from its cached kernel rows (goal <= 1 ms); reference: the same
  prediction with its kernel rows computed on the spot;
- validation mAP over the val split (~200 frames, goal <= 25 ms); reference: the same loop
  with kernel rows computed on the spot;
- the class scores of the val split alone (:func:`~wsl_gym.detector.rows.rows_matmul`);
  reference: torch's product of the same arrays (MKL's sgemm).

The banks' kernel rows are computed once before the timed loops (the env does this once
per scenario); that one-off cost is printed too.

    python benchmarks/detector_speed.py [SCENARIO_DIR] [--threads 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from wsl_gym.data import load_scenario
from wsl_gym.detector import Falkon
from wsl_gym.detector.bank import FrameBank
from wsl_gym.detector.protocol import seed_detector
from wsl_gym.detector.rows import rows_matmul
from wsl_gym.features.cache import load_features
from wsl_gym.metrics import evaluate_detections


def timed(fn, repeat: int = 1) -> tuple[float, object]:
    """Best wall time of ``repeat`` calls and the last result."""
    best, out = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


class OnTheSpot(FrameBank):
    """A bank that recomputes kernel rows and refinement features at every call (the
    reference)."""

    def kernel_block(self, frames: np.ndarray) -> np.ndarray:
        out = np.zeros((len(frames), self.features.boxes.shape[1], self.basis.n_centers),
                       dtype=np.float32)
        for f, i in enumerate(frames):
            X = self.proposals(int(i))[1]
            out[f, :len(X)] = self.basis.phi(X)
        return out

    def candidate_rows(self, frames: np.ndarray, rois: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        at = (frames[:, None], rois)
        X = self.features.roi_features[at].reshape(rois.size, -1)
        return (self.basis.refine_features(X),
                self.features.boxes[at].reshape(rois.size, 4).astype(np.float64))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("scenario_dir", nargs="?", type=Path,
                        default=Path("scenarios/large-shift"))
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenario = load_scenario(args.scenario_dir)
    feats = load_features(scenario)

    t_fit, det = timed(lambda: seed_detector(scenario, feats))
    X, Y = det.training_set()
    cfg = det.config
    t_ref, _ = timed(lambda: Falkon(cfg.sigma, penalty=cfg.penalty, maxiter=50,
                                    solver="gram").fit(X, Y, centers=det.basis_.centers))
    print(f"seed fit: {t_fit:.2f} s (goal 10 s) on {len(scenario.labeled)} frames, "
          f"{det.n_rows_} training rows; one plain FALKON refit of those rows {t_ref:.2f} s "
          f"(ratio {t_fit / t_ref:.2f})")

    stream = det.bank(feats["stream"], scenario.stream)
    val = det.bank(feats["val"], scenario.val)
    t_bank, _ = timed(lambda: (stream.precompute(), val.precompute()))
    print(f"kernel rows of stream + val ({len(stream) + len(val)} frames), once: {t_bank:.1f} s")

    for count in (1, 50):
        examples = [stream.ground_truth(i) for i in range(count)]

        def add_and_retrain(examples=examples):
            new = det.copy()
            for e in examples:
                new.add(e)
            return new.retrain()

        t_add, updated = timed(add_and_retrain, repeat=5)
        X2, Y2 = updated.training_set()
        t_refit, _ = timed(lambda X2=X2, Y2=Y2: Falkon(
            cfg.sigma, penalty=cfg.penalty, maxiter=50, solver="gram").fit(
                X2, Y2, centers=det.basis_.centers))
        goal = " (goal 30 ms)" if count == 1 else ""
        print(f"add {count} queried frame(s) + retrain: {t_add * 1e3:.1f} ms{goal}, copy "
              f"included; refit from scratch {t_refit * 1e3:.0f} ms "
              f"(ratio {t_add / t_refit:.3f})")

    n = 200
    t_pred, _ = timed(lambda: [det.predict(stream, i) for i in range(n)], repeat=3)
    spot = OnTheSpot(feats["stream"], scenario.stream, det.basis_)
    t_spot, _ = timed(lambda: [det.predict(spot, i) for i in range(20)])
    per_frame, per_frame_spot = t_pred / n, t_spot / 20
    print(f"predict: {per_frame * 1e3:.2f} ms per frame (goal 1 ms); with kernel rows "
          f"computed on the spot {per_frame_spot * 1e3:.1f} ms "
          f"(ratio {per_frame / per_frame_spot:.3f})")

    t_val, metrics = timed(lambda: det.evaluate(val), repeat=3)
    gt = scenario.annotations("val")
    val_spot = OnTheSpot(feats["val"], scenario.val, det.basis_)
    t_val_spot, _ = timed(lambda: evaluate_detections(
        [det.predict(val_spot, i).as_dict() for i in range(len(val_spot))], gt))
    print(f"val mAP of {len(val)} frames: {t_val * 1e3:.0f} ms (goal 25 ms), mAP "
          f"{metrics.map:.3f}; with kernel rows on the spot {t_val_spot * 1e3:.0f} ms "
          f"(ratio {t_val / t_val_spot:.3f})")

    rows = val.kernel_block(np.arange(len(val)))
    rows = rows.reshape(-1, rows.shape[2])
    t_rows, _ = timed(lambda: rows_matmul(rows, det._beta32), repeat=5)
    t_torch, _ = timed(lambda: torch.from_numpy(rows) @ torch.from_numpy(det._beta32), repeat=5)
    print(f"class scores of the val split ({len(rows)} kernel rows x {det.n_classes}): "
          f"{t_rows * 1e3:.1f} ms; torch's product {t_torch * 1e3:.1f} ms "
          f"(ratio {t_rows / t_torch:.2f})")


if __name__ == "__main__":
    main()
