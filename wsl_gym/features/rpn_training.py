"""Training and evaluation of the class-agnostic RPN head on frozen backbone maps.

Standard RPN recipe: an anchor is positive when its IoU with a box is at least
``positive_iou`` (or it is the best anchor of that box), negative below ``negative_iou``;
each image contributes ``anchors_per_image`` sampled anchors, at most half positive;
loss = binary cross-entropy on objectness + smooth-L1 on the positives' deltas. The
backbone maps are computed once and kept in memory (float16).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from wsl_gym._progress import progress_bar
from wsl_gym.data.boxes import box_iou, encode_deltas
from wsl_gym.data.images import read_image
from wsl_gym.data.scenario import Frame
from wsl_gym.features.extractor import FeatureExtractor, to_input_boxes
from wsl_gym.features.rpn import RPNConfig, RPNHead, fuse_maps, grid_anchors


@dataclass(frozen=True)
class RPNTrainingConfig:
    """Optimisation settings of `train_rpn`."""

    epochs: int = 10
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    anchors_per_image: int = 256
    positive_fraction: float = 0.5
    positive_iou: float = 0.6
    negative_iou: float = 0.3
    seed: int = 0


def anchor_targets(
    anchors: np.ndarray, boxes: np.ndarray, config: RPNTrainingConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Labels (A,) int8 (1 positive, 0 negative, -1 ignored) and (A, 4) float32 deltas of
    each anchor to its best-matching box (zero where there is no box)."""
    labels = np.zeros(len(anchors), np.int8)
    deltas = np.zeros((len(anchors), 4), np.float32)
    if len(boxes) == 0:
        return labels, deltas
    iou = box_iou(anchors, boxes)
    best_box = iou.argmax(axis=1)
    best_iou = iou[np.arange(len(anchors)), best_box]
    labels[(best_iou >= config.negative_iou) & (best_iou < config.positive_iou)] = -1
    labels[best_iou >= config.positive_iou] = 1
    for j in range(len(boxes)):  # every box gets its best anchors
        top = iou[:, j].max()
        if top > 0:
            winners = np.flatnonzero(iou[:, j] == top)
            labels[winners] = 1
            best_box[winners] = j
    pos = labels == 1
    deltas[pos] = encode_deltas(anchors[pos], boxes[best_box[pos]])
    return labels, deltas


def _cache_maps(
    extractor: FeatureExtractor, frames: Sequence[Frame], names: tuple[str, ...], desc: str
) -> tuple[list[dict[str, torch.Tensor]], list[np.ndarray]]:
    """Backbone maps (float16) and input-pixel boxes of every frame."""
    maps_out, boxes_out = [], []
    bs = extractor.config.batch_size
    with progress_bar(len(frames), desc) as bar:
        for start in range(0, len(frames), bs):
            chunk = frames[start:start + bs]
            images = [read_image(f.image_path) for f in chunk]
            maps, scale = extractor.backbone_maps(images)
            for i, f in enumerate(chunk):
                maps_out.append({n: maps[n][i].to(torch.float16).clone() for n in names})
                boxes_out.append(to_input_boxes(f.boxes, scale))
            bar.update(len(chunk))
    return maps_out, boxes_out


def train_rpn(
    extractor: FeatureExtractor, frames: Sequence[Frame], rpn_config: RPNConfig = RPNConfig(),
    config: RPNTrainingConfig = RPNTrainingConfig(),
) -> tuple[RPNHead, list[dict[str, float]]]:
    """Train an `RPNHead` on ``frames`` (all of one image size); returns it frozen in eval
    mode and the per-epoch history (loss, objectness loss, box loss, seconds)."""
    maps, boxes = _cache_maps(extractor, frames, rpn_config.maps, "rpn: features")
    fused0 = fuse_maps({k: v[None] for k, v in maps[0].items()}, rpn_config.maps)
    grid = tuple(fused0.shape[-2:])
    anchors = grid_anchors(grid[0], grid[1], rpn_config)
    targets = [anchor_targets(anchors, b, config) for b in boxes]
    gen = torch.Generator().manual_seed(config.seed)
    head = RPNHead(fused0.shape[1], rpn_config)
    head.reset_parameters(gen)
    opt = torch.optim.AdamW(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps = config.epochs * -(-len(frames) // config.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=steps,
                                                pct_start=0.1)
    history = []
    n_pos_max = int(config.anchors_per_image * config.positive_fraction)
    with progress_bar(steps, "rpn: training", unit="batch") as bar:
        for epoch in range(config.epochs):
            start, totals = time.perf_counter(), np.zeros(3)
            order = torch.randperm(len(frames), generator=gen).tolist()
            for b in range(0, len(order), config.batch_size):
                idx = order[b:b + config.batch_size]
                batch = {n: torch.stack([maps[i][n] for i in idx]) for n in rpn_config.maps}
                logits, deltas = head(fuse_maps(batch, rpn_config.maps))
                cls_terms, box_terms, n_sampled = [], [], 0
                for k, i in enumerate(idx):
                    labels = torch.from_numpy(targets[i][0])
                    pos = torch.nonzero(labels == 1).flatten()
                    neg = torch.nonzero(labels == 0).flatten()
                    pos = pos[torch.randperm(len(pos), generator=gen)[:n_pos_max]]
                    n_neg = config.anchors_per_image - len(pos)
                    neg = neg[torch.randperm(len(neg), generator=gen)[:n_neg]]
                    sel = torch.cat([pos, neg])
                    target = torch.cat([torch.ones(len(pos)), torch.zeros(len(neg))])
                    cls_terms.append(F.binary_cross_entropy_with_logits(
                        logits[k, sel], target, reduction="sum"))
                    box_target = torch.from_numpy(targets[i][1][pos.numpy()])
                    box_terms.append(F.smooth_l1_loss(deltas[k, pos], box_target,
                                                      beta=1 / 9, reduction="sum"))
                    n_sampled += len(sel)
                cls_loss = torch.stack(cls_terms).sum() / n_sampled
                box_loss = torch.stack(box_terms).sum() / n_sampled
                loss = cls_loss + box_loss
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                totals += len(idx) * np.array([loss.item(), cls_loss.item(), box_loss.item()])
                bar.update(1)
            totals /= len(frames)
            history.append({"epoch": epoch + 1, "loss": float(totals[0]),
                            "objectness_loss": float(totals[1]), "box_loss": float(totals[2]),
                            "seconds": time.perf_counter() - start})
    for p in head.parameters():
        p.requires_grad_(False)
    return head.eval(), history


def proposal_recall(
    extractor: FeatureExtractor, frames: Sequence[Frame],
    thresholds: Sequence[float] = (0.5, 0.7), desc: str = "rpn: recall",
) -> dict[str, float]:
    """Share of non-difficult boxes covered by a proposal with IoU >= each threshold,
    and the mean number of proposals per image."""
    best: list[np.ndarray] = []
    counts = []
    bs = extractor.config.batch_size
    with progress_bar(len(frames), desc) as bar:
        for start in range(0, len(frames), bs):
            chunk = frames[start:start + bs]
            feats = extractor.extract([read_image(f.image_path) for f in chunk])
            for f, r in zip(chunk, feats, strict=True):
                gt = f.boxes[~f.difficult]
                counts.append(len(r.boxes))
                if len(gt):
                    best.append(box_iou(gt, r.boxes).max(axis=1) if len(r.boxes)
                                else np.zeros(len(gt)))
            bar.update(len(chunk))
    best_all = np.concatenate(best) if best else np.zeros(0)
    out = {f"recall@{t}": float((best_all >= t).mean()) if len(best_all) else 0.0
           for t in thresholds}
    out["boxes"] = int(len(best_all))
    out["proposals_per_image"] = float(np.mean(counts)) if counts else 0.0
    return out
