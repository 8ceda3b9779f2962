"""CIV's scoring of stitched images: raw kernel rows scored as ``K alpha`` (what CIV does:
``OnlineDetector.kernel_top``, checked against every RoI scored in float64) against the
whitened rows the banks hold, ``Phi beta`` (the reference), and the rows store's quantised
whitened rows (``CIVConfig(rows="int16")``: int16 rows with a scale per row, float16
refinement features) against the exact path, on the same stitched images; and
``CIVConfig(proposals=N)`` (only each image's first N RoIs by objectness), alone and with
int16 rows, against the exact path.

For two models (the seed, and the seed after ``--queries`` stream frames' ground truth, so
that more detections are confident), CIV plans its trials on ``--frames`` stream frames
(the first ones; the env's settings: threshold 0, 5 trials of the 5 best detections).
Every stitched image is extracted once (or read from the scenario's CIV cache) and scored
both ways. It prints how many trials, detections and frames get the same verdict, the
largest score difference, and the time per stitched image of each way's rows (one thread,
the same images, measured in the same run).

    python benchmarks/civ_scoring.py [--scenario large-shift] [--frames 300] [--queries 30]
        [--proposals 50 100 150]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from wsl_gym.detector import DetectorConfig
from wsl_gym.detector.online import DETECTION_THRESHOLD
from wsl_gym.envs.assets import load_assets, resolve_scenario
from wsl_gym.features.extractor import FeatureExtractor
from wsl_gym.scoring.civ import CIVConfig, CrossImageValidator
from wsl_gym.scoring.civ_store import quantise_rows, quantised_scores


def verdicts(civ, det, trials, rows, score) -> tuple[np.ndarray, np.ndarray]:
    """Per trial: success and the top RoI's score, scoring each image with ``score``
    (``score(rows, label)``: all RoIs' scores, or the top RoI's index and score)."""
    tops = []
    for t in trials:
        s = score(rows[t.key][1], t.label)
        tops.append(s if isinstance(s, tuple) else (int(np.argmax(s)), float(np.max(s))))
    ok = civ.successes(det, trials, tops, [rows[t.key][0] for t in trials],
                       [rows[t.key][2] for t in trials])
    return ok, np.array([score for _, score in tops])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="large-shift")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--proposals", type=int, nargs="*", default=[50, 100, 150],
                        help="the CIVConfig(proposals=N) settings to compare")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as in a benchmark worker
    root = resolve_scenario(args.scenario)
    assets = load_assets(root, DetectorConfig())
    stream = assets.bank("stream")
    config = CIVConfig(threshold=DETECTION_THRESHOLD)
    civ = CrossImageValidator(FeatureExtractor(), assets.scenario.labeled, config,
                              root / "features" / "civ", root=root)
    civ.memory_bytes = 0  # every image from disk: both ways score the same features
    later = assets.seed.copy()
    for i in range(args.queries):
        later.add(stream.ground_truth(i))
    later.retrain()
    totals = {"trials": 0, "same trials": 0, "detections": 0, "same detections": 0,
              "frames": 0, "same frames": 0}
    max_diff, seconds, images = 0.0, {"K alpha": 0.0, "Phi beta": 0.0}, 0
    q_same = {"trials": 0, "frames": 0, "max diff": 0.0}
    top_same = {"trials": 0, "max diff": 0.0, "rescored": 0, "rows": 0}
    first = {(n, kind): {"trials": 0, "frames": 0} for n in args.proposals
             for kind in ("float32", "int16")}
    for name, det in (("seed", assets.seed), (f"after {args.queries} queries", later)):
        for i in range(args.frames):
            checked, trials = civ.plan(i, assets.scenario.stream[i], det.predict(stream, i))
            if not trials:
                continue
            civ._scoring_rows(det, assets.scenario.stream[i], trials)  # extract if missing
            loaded = {t.key: civ._load(t.key) for t in trials}
            feats = [f for _, f in loaded.values()]
            basis = det.basis_
            start = time.perf_counter()
            raw = [basis.scoring_rows(f, whiten=False) for f in feats]
            seconds["K alpha"] += time.perf_counter() - start
            start = time.perf_counter()
            whitened = [basis.scoring_rows(f) for f in feats]
            seconds["Phi beta"] += time.perf_counter() - start
            images += len(feats)
            ours = {k: (loaded[k][0], *r) for k, r in zip(loaded, raw, strict=True)}
            ref = {k: (loaded[k][0], *r) for k, r in zip(loaded, whitened, strict=True)}
            ok, s = verdicts(civ, det, trials, ours, det.kernel_top)
            ok_64, s_64 = verdicts(civ, det, trials, ours, det.kernel_scores)
            top_same["trials"] += int((ok == ok_64).sum())
            for t in trials:  # the rows kernel_top scores again in float64
                s32 = ours[t.key][1] @ det._alpha32[t.label]
                top_same["rescored"] += int(
                    (s32 >= s32.max() - 2 * det._alpha32_bound[t.label]).sum())
                top_same["rows"] += len(s32)
            top_same["max diff"] = max(top_same["max diff"], float(np.abs(s - s_64).max()))
            ok_ref, s_ref = verdicts(civ, det, trials, ref,
                                     lambda P, c, d=det: d.score_rows(P)[:, c])
            max_diff = max(max_diff, float(np.abs(s - s_ref).max()))
            quantised = {}
            for k, (_, P, R) in ref.items():
                q, scale = quantise_rows(P)
                quantised[k] = (loaded[k][0], (q, scale), R.astype(np.float16))
            ok_q, s_q = verdicts(civ, det, trials, quantised,
                                 lambda Q, c, d=det: quantised_scores(*Q, d._beta32[:, c]))
            q_same["max diff"] = max(q_same["max diff"], float(np.abs(s - s_q).max()))
            q_same["trials"] += int((ok == ok_q).sum())
            per_detection = [np.array([t.detection == k for t in trials]) for k in
                             range(len(checked))]
            passed = [ok[m].sum() >= config.min_successes for m in per_detection]
            passed_ref = [ok_ref[m].sum() >= config.min_successes for m in per_detection]
            passed_q = [ok_q[m].sum() >= config.min_successes for m in per_detection]
            q_same["frames"] += all(passed) == all(passed_q)
            for n in args.proposals:  # the first n RoIs: what CIVConfig(proposals=n) stores
                for kind, rows_n, score in (
                        ("float32", {k: (b[:n], K[:n], R[:n]) for k, (b, K, R) in ours.items()},
                         det.kernel_top),
                        ("int16", {k: (b[:n], (Q[:n], sc[:n]), R[:n])
                                   for k, (b, (Q, sc), R) in quantised.items()},
                         lambda Q, c, d=det: quantised_scores(*Q, d._beta32[:, c]))):
                    ok_n, _ = verdicts(civ, det, trials, rows_n, score)
                    first[n, kind]["trials"] += int((ok == ok_n).sum())
                    first[n, kind]["frames"] += all(passed) == all(
                        ok_n[m].sum() >= config.min_successes for m in per_detection)
            totals["trials"] += len(trials)
            totals["same trials"] += int((ok == ok_ref).sum())
            totals["detections"] += len(passed)
            totals["same detections"] += int(np.sum(np.equal(passed, passed_ref)))
            totals["frames"] += 1
            totals["same frames"] += all(passed) == all(passed_ref)
        print(f"{name}: {totals['trials']} trials so far")
    print(f"identical trial verdicts: {totals['same trials']} of {totals['trials']}; "
          f"detection verdicts: {totals['same detections']} of {totals['detections']}; "
          f"frame verdicts: {totals['same frames']} of {totals['frames']}; "
          f"largest |top score difference| {max_diff:.2e}")
    n_t, n_f = max(totals["trials"], 1), max(totals["frames"], 1)
    print(f"kernel_top (a float32 product, float64 near the top) against every RoI in "
          f"float64 (kernel_scores): identical trial verdicts {top_same['trials']} of "
          f"{totals['trials']}; largest |top score difference| {top_same['max diff']:.2e}; "
          f"rows rescored in float64 {100 * top_same['rescored'] / max(top_same['rows'], 1):.1f}%")
    print(f"rows int16 (CIVConfig(rows='int16')) against the exact path (K alpha, float64): "
          f"identical trial verdicts {100 * q_same['trials'] / n_t:.2f}% "
          f"({q_same['trials']} of {totals['trials']}), frame verdicts "
          f"{100 * q_same['frames'] / n_f:.2f}% ({q_same['frames']} of {totals['frames']}); "
          f"largest |top score difference| {q_same['max diff']:.2e}")
    for (n, kind), same in first.items():
        print(f"proposals {n} (CIVConfig(proposals={n}, rows={kind!r})) against the exact "
              f"path: identical trial verdicts {100 * same['trials'] / n_t:.2f}% "
              f"({same['trials']} of {totals['trials']}), frame verdicts "
              f"{100 * same['frames'] / n_f:.2f}% ({same['frames']} of {totals['frames']})")
    ms = {k: 1000 * v / images for k, v in seconds.items()}
    print(f"rows of one stitched image (1 thread, {images} images): K alpha "
          f"{ms['K alpha']:.1f} ms, Phi beta (reference) {ms['Phi beta']:.1f} ms; "
          f"ratio {ms['Phi beta'] / ms['K alpha']:.2f}")


if __name__ == "__main__":
    main()
