"""How a motion model's scores move when the sensor reads the same scene a little differently:
an analysis, not a product feature.

Every scan of every window is changed before it is encoded, in its own LiDAR frame: the points
are shifted by ``dz`` metres in z (as a sensor mounted ``dz`` lower would see them; the sensor
origins stay where the poses put them) or their remission is scaled by ``s`` (clipped to
[0, 1], as another unit's calibration would). A model that reads motion from the scans'
differences scores the same; one that reads absolute heights or remission does not.

Decoded by the motion task itself (``Task.decode``: its threshold and ``seed_threshold``
hysteresis, or ``--seed-threshold``; windows without a past are static, as the task's forward
makes them with ``static_without_past``). Scored as ``bevmtl-composite score`` does with
``--points`` (points take the task's ``point_outputs``: its ground rule, the checkpoint's
``ground_clearance`` or ``--ground-clearance``; moving IoU and recall pooled over the
``--movers`` sequences, false-positive points per scan over every sequence, inside the
encoder's grid), else in BEV cells with the moving labels of each sequence's first window
ignored.

    .venv/bin/python scripts/input_shift.py CKPT data/real_composite \\
        00,01,02,03,04,05,06,07 --points --movers 00,01,02,03 --dz 0,0.1,-0.1 --remission 1
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import numpy as np
from free_space_gate import Analysis, Tally, analysis_arguments  # scripts/, beside this one

from bevmtl.data.semantickitti import Frame, Window


def changed(window: Window, dz: float, remission: float) -> Window:
    """``window`` with every scan's points shifted by ``dz`` [m] in z of its own LiDAR frame and
    their remission scaled by ``remission`` (then clipped to [0, 1]); poses, labels unchanged.
    A padded slot stays the same object as the scan it repeats, as every loader builds it (the
    encoder reuses its raster, and the task's ``static_without_past`` compares them)."""
    done: dict[int, Frame] = {}
    for frame in window.frames:
        if id(frame) not in done:
            pts = frame.points.copy()  # (N, 4) float32: x, y, z [m], remission
            pts[:, 2] += np.float32(dz)
            pts[:, 3] = np.clip(pts[:, 3] * np.float32(remission), 0.0, 1.0)
            done[id(frame)] = replace(frame, points=pts)
    return replace(window, frames=tuple(done[id(frame)] for frame in window.frames))


def main() -> None:
    p = analysis_arguments(__doc__.split("\n\n")[0])
    p.add_argument("--dz", default="0,0.1,-0.1", help="z shifts [m], comma-separated")
    p.add_argument("--remission", default="1", help="remission scales, comma-separated")
    args = p.parse_args()
    run = Analysis.from_args(args)
    task = run.task
    changes = [
        (float(dz), float(s)) for dz in args.dz.split(",") for s in args.remission.split(",")
    ]
    unit = "points" if args.points else "cells"
    print(f"threshold {task.threshold:g}, seed threshold {task.seed_threshold:g}")
    print(f"| z shift [m] | remission scale | moving IoU | recall | FP {unit} per scan |")
    print("|---|---|---|---|---|")
    for dz, scale in changes:
        counted = Tally()
        # the forward makes a window without a past static
        for w in run.windows(change=partial(changed, dz=dz, remission=scale)):
            moving = task.decode(w.raw)["moving"][0].numpy()
            counted.add(w.target.predicted(moving), w.target, w.pooled)
        print(f"| {dz:+g} | {scale:g} |" + counted.cells(), flush=True)


if __name__ == "__main__":
    main()
