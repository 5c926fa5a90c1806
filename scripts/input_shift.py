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

import numpy as np
import torch
from free_space_gate import (  # scripts/, beside this one
    Tally,
    Targets,
    analysis_arguments,
    load_for_analysis,
)

from bevmtl.data.labels import MotionLabelMap
from bevmtl.data.semantickitti import Frame, SemanticKITTISequence, Window, load_window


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
    model, cfg, _, encoder = load_for_analysis(
        args.ckpt, args.tta, args.seed_threshold, args.ground_clearance
    )
    task = model.tasks["motion"]
    num_frames = int(cfg.get("data", {}).get("num_frames", 3))
    label_map = MotionLabelMap.default()
    movers = set(args.movers.split(",")) if args.movers else None
    changes = [
        (float(dz), float(s)) for dz in args.dz.split(",") for s in args.remission.split(",")
    ]
    unit = "points" if args.points else "cells"
    print(f"threshold {task.threshold:g}, seed threshold {task.seed_threshold:g}")
    print(f"| z shift [m] | remission scale | moving IoU | recall | FP {unit} per scan |")
    print("|---|---|---|---|---|")
    for dz, scale in changes:
        counted = Tally()
        for name in args.sequences.split(","):
            seq = SemanticKITTISequence(args.root / "sequences" / name)
            for t in range(len(seq)):
                window = changed(load_window(seq, t, num_frames), dz, scale)
                enc = encoder.encode_window(window, label_map)
                with torch.no_grad():  # the forward makes a window without a past static
                    raw = model({"bev": torch.from_numpy(enc.bev)[None]})["motion"]
                moving = task.decode(raw)["moving"][0].numpy()
                where = f"{name} window {t}"
                target = Targets.of(window, enc, label_map, where, args.points, t == 0, task)
                counted.add(target.predicted(moving), target, movers is None or name in movers)
        print(f"| {dz:+g} | {scale:g} |" + counted.cells(), flush=True)


if __name__ == "__main__":
    main()
