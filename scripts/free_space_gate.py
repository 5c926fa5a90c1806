"""What a hard free-space gate would do to a motion model: an analysis, not a product feature.

For every window of the sequences given, the checkpoint's moving mask is split into connected
components (8-neighbour, frame t's grid) and a component is kept only where free-space evidence
(``bevmtl.data.visibility``) reaches ``tau``. With window ``k = 0`` the evidence is the share of
"seen through" points among all the component's points; with ``k >= 1`` it is the largest such
share, over the component's cells, in a ``k x k`` window about the cell (which also reaches
evidence just outside the mask). Seen-through points are

* one-way: scan t's points lying where scan t-1 or t-2 saw through (what ``free_space`` holds);
* two-way: plus the past scans' points (compensated into frame t) lying where scan t sees
  through: space an object left, which a receding object shows and the one-way test cannot.

It prints, per decode threshold (``--thresholds``: the task's ``threshold`` decode option,
the moving probability above which a cell is moving, in the regions its ``seed_threshold``
keeps: the checkpoint's own, or ``--seed-threshold``), evidence kind, window and evidence
threshold, the moving IoU, recall and false positives per scan; ``--taus ''`` prints only the
ungated rows, an operating-point sweep. ``--points`` scores points as ``bevmtl-composite
score`` does (every labelled point of frame t, through the task's ``point_outputs``: its ground
rule, the checkpoint's ``ground_clearance`` or ``--ground-clearance``; points outside the grid
are predicted static;
IoU and recall over the ``--movers`` sequences, false positives over all scans, as
``bevmtl-composite score`` pools them); otherwise BEV cells as
the validation ``bev_iou`` does.

    .venv/bin/python scripts/free_space_gate.py CKPT data/synthetic 16,17,18,19
    .venv/bin/python scripts/free_space_gate.py CKPT data/real_composite 00,01,02,03,04,05,06,07 \\
        --points --movers 00,01,02,03

``--instances`` prints instead, per moving class, how many moving objects of frame t (at least
10 points in the grid, instance ids from the labels) have no one-way evidence on any of their
points, and how far and how radially those moved since scan t-1 (centroids after compensation).

Needs scipy (connected components).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy import ndimage

from bevmtl.checkpoint import grid_from_config, load_model
from bevmtl.data.bev import BEVEncoder, EncodedWindow
from bevmtl.data.labels import IGNORE, MOVING, MotionLabelMap
from bevmtl.data.motion import compensate, relative_transform
from bevmtl.data.semantickitti import SemanticKITTISequence, Window, load_window
from bevmtl.data.visibility import RangeImage
from bevmtl.geometry import BEVGrid
from bevmtl.models.multitask import TEST_TIME_AUGMENTATIONS
from bevmtl.tasks.motion import local_floor


@dataclass
class Tally:
    """Moving-class counts pooled as ``bevmtl-composite score`` pools them: true positives,
    false positives and false negatives over the windows of the sequences the IoU is over
    (``--movers``; every sequence without it), false positives and windows over every one."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    fp_all: int = 0
    windows: int = 0

    def add(self, pred: np.ndarray, target: Targets, pooled: bool) -> None:
        """Count one window: ``pred`` (what ``target.predicted`` gives) against its labels;
        ``pooled``: the window's sequence is one the IoU is over."""
        false = int(np.count_nonzero(pred & ~target.truth & target.labelled))
        self.fp_all += false
        self.windows += 1
        if pooled:
            self.tp += int(np.count_nonzero(pred & target.truth & target.labelled))
            self.fp += false
            self.fn += int(np.count_nonzero(~pred & target.truth & target.labelled))

    @property
    def iou(self) -> float:
        return self.tp / max(self.tp + self.fp + self.fn, 1)

    @property
    def recall(self) -> float:
        return self.tp / max(self.tp + self.fn, 1)

    @property
    def fp_per_scan(self) -> float:
        return self.fp_all / max(self.windows, 1)

    def cells(self) -> str:
        """``| IoU | recall | FP per scan |``, the tail of every table row here."""
        return f" {self.iou:.3f} | {self.recall:.3f} | {self.fp_per_scan:.1f} |"


@dataclass(frozen=True)
class Targets:
    """What one window's prediction is scored against: per point of frame t (``cells``: each
    point's flat cell, -1 outside the grid, where it is predicted static) or, with ``cells``
    None, per BEV cell of frame t's grid. ``truth`` and ``labelled``: ``(M,)`` bool, moving and
    not ignored, ``M`` points or ``H * W`` cells. With a ``task``, the cells are its ``refine``
    by frame t's points (``point_cells``, ``heights``: z [m], frame t) and points take its
    ``point_outputs``: its ground rule too."""

    truth: np.ndarray
    labelled: np.ndarray
    cells: np.ndarray | None
    heights: np.ndarray | None = None
    task: Any = None
    point_cells: np.ndarray | None = None
    #: ``local_floor`` per ``(ground_window, (H, W))``, filled by ``_decoded`` (the dict is
    #: mutable inside the frozen record)
    floors: dict[tuple[int, tuple[int, ...]], torch.Tensor] = field(
        default_factory=dict, compare=False, repr=False
    )

    @classmethod
    def of(
        cls,
        window: Window,
        enc: EncodedWindow,
        label_map: MotionLabelMap,
        where: str,
        points: bool,
        ignore_moving: bool = False,
        task: Any = None,
    ) -> Targets:
        """Frame t's labels of ``window`` (encoded as ``enc``; ``where`` names it in the error
        if it has none): its points' motion labels with ``points``, else the BEV motion
        labels, whose moving cells ``ignore_moving`` ignores (a sequence's first window, as
        the synthetic default's ``unseen_motion_splits``). ``task``: the motion task whose
        back-projection the points take (None: each point its cell's decision)."""
        semantic = window.frames[0].semantic
        if semantic is None or enc.motion is None:
            raise SystemExit(f"{where}: no labels to score against")
        if points:
            motion = label_map.motion(semantic)
            return cls(motion == MOVING, motion != IGNORE, enc.cells, enc.heights, task)
        motion = enc.motion.reshape(-1).copy()
        if ignore_moving:
            motion[motion == MOVING] = IGNORE
        return cls(motion == MOVING, motion != IGNORE, None, enc.heights, task, enc.cells)

    def _decoded(self, moving: np.ndarray) -> dict[str, torch.Tensor]:
        """``{"moving": (H, W)}`` for the task, with the window's ``floor`` where its ground
        rule is on: computed once per window and ground window (``local_floor``), however many
        gates and thresholds are scored against it."""
        decoded = {"moving": torch.from_numpy(moving)}
        cells = self.point_cells if self.cells is None else self.cells
        rule_on = self.task is not None and self.task.ground_clearance > 0
        if rule_on and self.heights is not None and cells is not None:
            key = (self.task.ground_window, moving.shape)
            if key not in self.floors:
                z, where = torch.from_numpy(self.heights), torch.from_numpy(cells)
                self.floors[key] = local_floor(z, where, moving.shape, self.task.ground_window)
            decoded["floor"] = self.floors[key]
        return decoded

    def predicted(self, moving: np.ndarray) -> np.ndarray:
        """``moving`` ``(H, W)`` bool cells as ``(M,)``: per point (static outside the grid;
        through the task's ``point_outputs`` where there is one) or the cells themselves (the
        task's ``refine`` where there is one)."""
        heights = None if self.heights is None else torch.from_numpy(self.heights)
        if self.cells is None:
            if self.task is not None and self.point_cells is not None:
                cells = torch.from_numpy(self.point_cells)
                refined = self.task.refine(self._decoded(moving), cells, heights)
                moving = refined["moving"].numpy()
            return np.asarray(moving, dtype=bool).reshape(-1)
        flat = moving.reshape(-1)
        if self.task is not None:
            cells = torch.from_numpy(self.cells)
            out = self.task.point_outputs(self._decoded(moving), cells, heights)
            return np.asarray(out["moving"].numpy(), dtype=bool)
        pred = np.zeros(len(self.cells), dtype=bool)
        inside = self.cells >= 0
        pred[inside] = flat[self.cells[inside]]
        return pred


def evidence_counts(
    window: Window, grid: BEVGrid, cells: np.ndarray
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per cell of frame t's grid (flat, ``(H * W,)``): (seen-through points, points), one-way
    and two-way. ``cells (N_t,)`` is frame t's flat cell per point (-1 outside)."""
    n = grid.num_cells
    inside = cells >= 0
    xyz_t = window.frames[0].points[inside]
    points_t = np.bincount(cells[inside], minlength=n).astype(np.float64)
    free_t = np.zeros(len(xyz_t), dtype=bool)
    left = np.zeros(n)
    points_k = np.zeros(n)
    image_t = RangeImage.from_points(window.frames[0].points)
    for k in range(1, window.num_frames):
        if window.padded[k]:
            continue
        rel = relative_transform(window.poses[k], window.poses[0])
        past = RangeImage.from_points(window.frames[k].points, rel[:3, 3], transform=rel)
        free_t |= past.free(xyz_t)
        moved = compensate(window.frames[k].points, window.poses[k], window.poses[0])
        ck = grid.linear_index(moved)
        ok = ck >= 0
        vacated = image_t.free(moved[ok])
        left += np.bincount(ck[ok][vacated], minlength=n)
        points_k += np.bincount(ck[ok], minlength=n)
    seen_t = np.bincount(cells[inside][free_t], minlength=n).astype(np.float64)
    return {"one-way": (seen_t, points_t), "two-way": (seen_t + left, points_t + points_k)}


def component_evidence(
    moving: np.ndarray, seen: np.ndarray, points: np.ndarray, k: int
) -> np.ndarray:
    """``(H, W)`` evidence of the component each cell of ``moving (H, W) bool`` belongs to (0
    outside the mask), from per-cell counts ``seen`` and ``points`` (flat ``(H * W,)``) and the
    window ``k`` (0: the whole component)."""
    labels, count = ndimage.label(moving, structure=np.ones((3, 3)))
    if count == 0:
        return np.zeros(moving.shape)
    flat = labels.reshape(-1)
    best = np.zeros(count + 1)
    if k == 0:  # the whole component's share
        num = np.bincount(flat, weights=seen, minlength=count + 1)
        den = np.bincount(flat, weights=points, minlength=count + 1)
        best[1:] = (num / np.maximum(den, 1e-9))[1:]
        return best[labels]
    num = ndimage.uniform_filter(seen.reshape(moving.shape), k, mode="constant")
    den = ndimage.uniform_filter(points.reshape(moving.shape), k, mode="constant")
    share = num / np.maximum(den, 1e-9)
    best[1:] = ndimage.maximum(share, labels, index=np.arange(1, count + 1))
    return best[labels]


def instance_rows(window: Window, grid: BEVGrid) -> list[tuple[int, bool, float, float]]:
    """Per moving object of frame t with >= 10 points in the grid: (semantic id, any point with
    one-way evidence, displacement [m] of its centroid since scan t-1, the radial part of it
    [m], positive away from the sensor); NaNs where scan t-1 lacks the object."""
    frame, past = window.frames[0], window.frames[1]
    if frame.semantic is None or frame.instance is None or past.instance is None:
        raise SystemExit("--instances needs instance labels in frames t and t-1")
    cells = grid.linear_index(frame.points)
    counts = evidence_counts(window, grid, cells)
    inside = cells >= 0
    free = np.zeros(len(cells), dtype=bool)
    free[inside] = counts["one-way"][0][cells[inside]] > 0  # a cell with a seen-through point
    moved = compensate(past.points, window.poses[1], window.poses[0])
    out = []
    moving = inside & (frame.semantic >= 251) & (frame.semantic <= 259)
    pairs = np.unique(np.stack([frame.semantic[moving], frame.instance[moving]], axis=1), axis=0)
    for sem, inst in pairs.tolist():
        own = moving & (frame.semantic == sem) & (frame.instance == inst)
        if np.count_nonzero(own) < 10:
            continue
        centre = frame.points[own, :2].mean(axis=0)
        before = past.instance == inst
        step = radial = float("nan")
        if np.count_nonzero(before) >= 10:
            d = centre - moved[before, :2].mean(axis=0)
            step = float(np.linalg.norm(d))
            radial = float(d @ centre / max(float(np.linalg.norm(centre)), 1e-9))
        out.append((sem, bool(free[own].any()), step, radial))
    return out


def print_instances(rows: list[tuple[int, bool, float, float]]) -> None:
    print("| class | objects | without evidence | their median step | of them receding |")
    print("|---|---|---|---|---|")
    for sem in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == sem]
        lacking = [r for r in mine if not r[1]]
        steps = np.array([r[2] for r in lacking])
        receding = [r for r in lacking if r[3] > 0.5 * r[2]]
        median = f"{np.nanmedian(steps):.2f} m" if np.isfinite(steps).any() else "-"
        print(f"| {sem} | {len(mine)} | {len(lacking)} | {median} | {len(receding)} |")


def analysis_arguments(description: str) -> argparse.ArgumentParser:
    """The arguments of every analysis script here: a checkpoint, a dataset root and its
    sequences, points or cells, the sequences the IoU is over, test-time augmentation."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument(
        "ckpt", type=Path, nargs="+", help="a checkpoint; several: their ensemble (mean of softmax)"
    )
    p.add_argument("root", type=Path, help="dataset root holding sequences/NN")
    p.add_argument("sequences", help="comma-separated sequence names")
    p.add_argument("--points", action="store_true", help="score points, not BEV cells")
    p.add_argument("--movers", default="", help="with --points: the sequences the IoU is over")
    p.add_argument(
        "--tta", choices=TEST_TIME_AUGMENTATIONS, default="none", help="test-time augmentation"
    )
    p.add_argument(
        "--seed-threshold",
        type=float,
        default=None,
        help="the motion task's hysteresis (decode option seed_threshold; 0: plain "
        "thresholding); default: the checkpoint's own",
    )
    p.add_argument(
        "--ground-clearance",
        type=float,
        default=None,
        help="with --points: the motion task's ground rule (decode option ground_clearance, "
        "metres; 0: each point its cell's decision); default: the checkpoint's own",
    )
    return p


@dataclass(frozen=True)
class ScoredWindow:
    """One window of an analysis: sequence ``name``, position ``t``, the window, its encoding,
    the motion task's raw outputs (``{"logits": (1, 2, H, W)}``, the model's forward, so a
    window without a past is static), what it is scored against, and whether its sequence is
    one the IoU is pooled over."""

    name: str
    t: int
    window: Window
    enc: EncodedWindow
    raw: dict[str, torch.Tensor]
    target: Targets
    pooled: bool


@dataclass
class Analysis:
    """A checkpoint (or several, as their ensemble) run over the windows the arguments name
    (``analysis_arguments``), as ``bevmtl-eval`` runs it: the grid, channels and label rule it
    was trained with, its motion task's ``seed_threshold`` and ``ground_clearance`` unless the
    arguments give them; one torch thread (the windows come one at a time)."""

    model: Any
    cfg: dict[str, Any]
    grid: BEVGrid
    encoder: BEVEncoder
    root: Path
    sequences: list[str]
    points: bool
    movers: set[str] | None
    label_map: MotionLabelMap = field(default_factory=MotionLabelMap.default)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Analysis:
        torch.set_num_threads(1)
        ckpts: list[Path] = args.ckpt
        model, cfg = load_model(ckpts if len(ckpts) > 1 else ckpts[0])
        model.eval()
        given = {"seed_threshold": args.seed_threshold, "ground_clearance": args.ground_clearance}
        options = {k: v for k, v in given.items() if v is not None}
        if options:
            model.set_decode_options({"motion": options})
        grid = grid_from_config(cfg, str(ckpts[0]))
        model.set_test_time_augmentation(args.tta, grid)
        data = cfg.get("data", {})
        encoder = BEVEncoder(
            grid=grid,
            channels=data.get("channels", ("max_height",)),
            label_rule=data.get("label_rule", "any"),
        )
        movers = set(args.movers.split(",")) if args.movers else None
        return cls(
            model, cfg, grid, encoder, args.root, args.sequences.split(","), args.points, movers
        )

    @property
    def task(self) -> Any:
        """The model's motion task (its decode options are the analysis' operating point)."""
        return self.model.tasks["motion"]

    def windows(
        self, ignore_first: bool = True, change: Callable[[Window], Window] | None = None
    ) -> Iterator[ScoredWindow]:
        """Every window of the sequences in order, ``change`` applied before encoding; with
        ``ignore_first`` a sequence's first window's moving cells are ignored (cells only)."""
        num_frames = int(self.cfg.get("data", {}).get("num_frames", 3))
        for name in self.sequences:
            seq = SemanticKITTISequence(self.root / "sequences" / name)
            for t in range(len(seq)):
                window = load_window(seq, t, num_frames)
                if change is not None:
                    window = change(window)
                enc = self.encoder.encode_window(window, self.label_map)
                with torch.no_grad():
                    raw = self.model({"bev": torch.from_numpy(enc.bev)[None]})["motion"]
                target = Targets.of(
                    window,
                    enc,
                    self.label_map,
                    f"{name} window {t}",
                    self.points,
                    ignore_first and t == 0,
                    self.task,
                )
                pooled = self.movers is None or name in self.movers
                yield ScoredWindow(name, t, window, enc, raw, target, pooled)


def main() -> None:
    p = analysis_arguments(__doc__.split("\n\n")[0])
    p.add_argument("--windows", default="0,15", help="evidence windows k (cells; 0: component)")
    p.add_argument("--taus", default="0.01,0.02,0.03,0.05", help="evidence thresholds")
    p.add_argument(
        "--thresholds", default="0.5", help="decode thresholds (moving probability; 0.5: argmax)"
    )
    p.add_argument("--instances", action="store_true", help="moving objects without evidence")
    args = p.parse_args()
    if args.instances:
        grid = grid_from_config(load_model(args.ckpt[0])[1], str(args.ckpt[0]))
        rows = []
        for name in args.sequences.split(","):
            seq = SemanticKITTISequence(args.root / "sequences" / name)
            for t in range(2, len(seq)):
                rows += instance_rows(load_window(seq, t, 3), grid)
        print_instances(rows)
        return
    run = Analysis.from_args(args)
    windows = [int(k) for k in args.windows.split(",") if k] or [0]
    taus = [0.0] + [float(t) for t in args.taus.split(",") if t]
    thresholds = [float(t) for t in args.thresholds.split(",")]
    task = run.task
    # (threshold, kind, k, tau) -> counts; false positives over every window, the rest over
    # the --movers sequences (the twins hold the background's own road user, whose points the
    # IoU leaves to the sequences it is pooled over, as bevmtl-composite does); a sequence's
    # first window is scored as it is (this script's tables always did)
    tally: dict[tuple[float, str, int, float], Tally] = defaultdict(Tally)
    for w in run.windows(ignore_first=False):
        counts = evidence_counts(w.window, run.grid, w.enc.cells) if len(taus) > 1 else {}
        for thr in thresholds:
            task.set_decode_options({"threshold": thr})
            moving = task.decode(w.raw)["moving"][0].numpy()
            gates = [
                (kind, k, component_evidence(moving, seen, points, k))
                for kind, (seen, points) in counts.items()
                for k in windows
            ] or [("one-way", windows[0], np.ones(moving.shape))]
            for kind, k, ev in gates:
                for tau in taus:
                    kept = moving & (ev >= tau) if tau > 0 else moving
                    tally[(thr, kind, k, tau)].add(w.target.predicted(kept), w.target, w.pooled)
    unit = "points" if args.points else "cells"
    print(f"| threshold | evidence | window k | tau | moving IoU | recall | FP {unit} per scan |")
    print("|---|---|---|---|---|---|---|")
    for (thr, kind, k, tau), counted in sorted(tally.items()):
        if tau == 0 and (kind, k) != ("one-way", windows[0]):
            continue  # the ungated row once per threshold
        label = "none (ungated)" if tau == 0 else kind
        print(f"| {thr:g} | {label} | {k if tau else '-'} | {tau:g} |" + counted.cells())


if __name__ == "__main__":
    main()
