"""What asking for motion in two consecutive windows would do to a motion model: an analysis,
not a product feature.

Window t's moving probability (BEV, frame t) is compared with window t-1's, carried into frame t
with the two scans' poses (each cell centre of frame t is mapped into frame t-1 and takes the
cell it lands in; cells that land outside get 0) and widened by a k x k maximum filter (k cells:
how far an object may have moved in one scan, 10 Hz). A cell stays moving where both exceed the
threshold, i.e. where ``min(p_t, max_k(p_(t-1)))`` does. Windows t < 2 keep their own answer
(window 0 repeats one scan and is decoded static; window 1's predecessor is window 0).

With a seed threshold S above the threshold (the checkpoint's ``seed_threshold``, the motion
task's hysteresis, or ``--seed-threshold``; 0 turns it off), the rule applies to the seeds
instead: a connected region of cells with ``p_t`` above the threshold is moving where it holds
a cell with ``p_t > S`` that window t-1 calls moving too (``max_k(p_(t-1))`` above the
threshold); with k = 0 that is the task's own decoding (``grow_from_seeds``).

Scored as ``bevmtl-composite score`` does with ``--points`` (points take the task's
``point_outputs``: its ground rule, the checkpoint's ``ground_clearance`` or
``--ground-clearance``; moving IoU and recall pooled over
the ``--movers`` sequences, false-positive points per scan over every sequence, inside the
encoder's grid), else in BEV cells with the moving labels of each sequence's first window
ignored (the synthetic default's ``unseen_motion_splits``).

    .venv/bin/python scripts/temporal_gate.py CKPT data/real_composite \\
        00,01,02,03,04,05,06,07 --points --movers 00,01,02,03 --tta mirror
    .venv/bin/python scripts/temporal_gate.py CKPT data/synthetic 16,17,18,19 --tta mirror

Needs scipy (the maximum filter).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import numpy.typing as npt
import torch
from free_space_gate import Analysis, Tally, analysis_arguments  # scripts/, beside this one
from scipy import ndimage

from bevmtl.data.motion import relative_transform
from bevmtl.geometry import BEVGrid
from bevmtl.tasks.motion import grow_from_seeds


def carry_forward(
    prob_prev: npt.NDArray[np.float32],
    pose_prev: npt.NDArray[np.float64],
    pose_t: npt.NDArray[np.float64],
    grid: BEVGrid,
) -> npt.NDArray[np.float32]:
    """``prob_prev`` ``(H, W)`` (a map in scan t-1's LiDAR frame) resampled on scan t's grid:
    the value of the cell of frame t-1 holding each frame-t cell centre (nearest cell), 0 where
    that lies outside the grid. Poses: ``(4, 4)`` LiDAR-to-world, metres."""
    h, w = grid.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    centres = np.zeros((h * w, 4))
    centres[:, 0] = grid.x_range[0] + (rows.ravel() + 0.5) * grid.resolution
    centres[:, 1] = grid.y_range[0] + (cols.ravel() + 0.5) * grid.resolution
    centres[:, 3] = 1.0
    in_prev = centres @ relative_transform(pose_t, pose_prev).T  # frame t -> frame t-1
    r = np.floor((in_prev[:, 0] - grid.x_range[0]) / grid.resolution).astype(np.int64)
    c = np.floor((in_prev[:, 1] - grid.y_range[0]) / grid.resolution).astype(np.int64)
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    out = np.zeros(h * w, dtype=np.float32)
    out[ok] = prob_prev[r[ok], c[ok]]
    return out.reshape(h, w)


def main() -> None:
    p = analysis_arguments(__doc__.split("\n\n")[0])
    p.add_argument("--windows", default="0,7,15,21", help="k (cells); 0: no temporal gate")
    p.add_argument("--thresholds", default="0.5,0.7,0.9", help="moving-probability thresholds")
    args = p.parse_args()
    run = Analysis.from_args(args)
    seed = float(run.task.seed_threshold)
    ks = [int(k) for k in args.windows.split(",")]
    thresholds = [float(t) for t in args.thresholds.split(",")]
    # (threshold, k) -> counts; false positives over every window, the rest over --movers
    tally: dict[tuple[float, int], Tally] = defaultdict(Tally)
    previous: tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]] | None = None
    for w in run.windows():
        prob = torch.softmax(w.raw["logits"].float(), dim=1)[0, 1].numpy()
        pose = np.asarray(w.window.poses[0], dtype=np.float64)
        carried = None
        if previous is not None and w.t >= 2:  # t - 1 of the same sequence
            carried = carry_forward(*previous, pose, run.grid)
        previous = (prob, pose)
        for k in ks:
            widened = None
            if k > 0 and carried is not None:
                widened = ndimage.maximum_filter(carried, size=k)
            for thr in thresholds:
                if seed > thr:  # hysteresis: the previous window must agree on a seed
                    seeds = prob > seed
                    if widened is not None:
                        seeds &= widened > thr
                    region = torch.from_numpy(prob > thr)[None]
                    moving = grow_from_seeds(torch.from_numpy(seeds)[None], region)[0].numpy()
                else:
                    gated = prob if widened is None else np.minimum(prob, widened)
                    moving = gated > thr
                tally[(thr, k)].add(w.target.predicted(moving), w.target, w.pooled)
    unit = "points" if args.points else "cells"
    print(f"seed threshold {seed:g}" + (" (hysteresis where above the threshold)" if seed else ""))
    print(f"| threshold | k (cells) | moving IoU | recall | FP {unit} per scan |")
    print("|---|---|---|---|---|")
    for (thr, k), counted in sorted(tally.items()):
        print(f"| {thr:g} | {k if k else 'none'} |" + counted.cells())


if __name__ == "__main__":
    main()
