"""``bevmtl-composite``: build the real-scan composite validation set, score predictions on it.

Example::

    bevmtl-composite build data/real_composite --seed 0 --sequences 4
    bevmtl-eval ckpt_path=X.ckpt data=real_composite split=val predictions_dir=preds
    bevmtl-composite score data/real_composite preds

``build`` writes ``ROOT/sequences/NN`` (00 .. N-1 with walking persons and parked cars, N .. 2N-1
the same scans without persons) and ``ROOT/composite.json`` from the real scans under ``--shared``
(default ``../shared/data``, relative to the current directory; see
``bevmtl.data.real_composite``). ``score`` prints per sequence the point-level moving IoU and the
false-positive points per scan inside a BEV grid: the paper's, ``--grid NAME`` (conf/grid) or
the one a checkpoint was trained on (``--ckpt``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from bevmtl.cli.common import cli_errors
from bevmtl.data.real_composite import (
    CompositeScore,
    build_real_composite,
    read_composite_info,
    score_predictions,
    total_score,
)
from bevmtl.errors import BEVMTLError
from bevmtl.geometry import BEVGrid

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``bevmtl-composite``."""
    p = argparse.ArgumentParser(
        prog="bevmtl-composite",
        description="Real KITTI scans with real SemanticKITTI persons and cars pasted in.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    b = sub.add_parser("build", help="write the composite validation set to ROOT")
    b.add_argument("root", help="dataset root; sequences go to ROOT/sequences/NN")
    b.add_argument(
        "--shared",
        default=str(Path("..") / "shared" / "data"),
        help="folder holding kitti-odometry-seq00/ and semantickitti-seq08-pair/ "
        "(default ../shared/data, relative to the current directory)",
    )
    b.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    b.add_argument(
        "--sequences", type=int, default=4, help="sequences with persons (default 4; as many twins)"
    )
    b.add_argument("--overwrite", action="store_true", help="replace an existing ROOT")
    s = sub.add_parser("score", help="score bevmtl-eval predictions on a built composite")
    s.add_argument("root", help="the composite root")
    s.add_argument("predictions", help="bevmtl-eval's predictions_dir (sequences/NN/predictions)")
    where = s.add_mutually_exclusive_group()
    where.add_argument(
        "--ckpt", help="count false positives inside this checkpoint's grid (its data.grid)"
    )
    where.add_argument(
        "--grid", choices=("paper", "near", "small"), help="count them inside conf/grid/NAME"
    )
    return p


def score_grid(ckpt: str | None, name: str | None) -> BEVGrid:
    """The grid of the false-positive count: the checkpoint's, a ``conf/grid`` preset's, or the
    paper's (neither given)."""
    if ckpt is not None:
        from bevmtl.checkpoint import grid_from_config, read_checkpoint, stored_config

        return grid_from_config(stored_config(read_checkpoint(ckpt), ckpt), f"--ckpt {ckpt}")
    if name is None:
        return BEVGrid()
    import yaml

    import bevmtl.conf

    path = Path(bevmtl.conf.__file__).parent / "grid" / f"{name}.yaml"
    values = yaml.safe_load(path.read_text())
    return BEVGrid.from_dict(values)


def _fmt(value: float, digits: int = 3) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def _row(name: str, kind: str, score: CompositeScore) -> str:
    return (
        f"| {name} | {kind} | {score.scans} | {score.moving} | {score.tp} | {score.fp} | "
        f"{score.fn} | {_fmt(score.moving_iou)} | {_fmt(score.fp_per_scan, 1)} |"
    )


def score_table(root: str, predictions: str, grid: BEVGrid | None = None) -> str:
    """The markdown table of ``score_predictions`` per sequence, then pooled; false positives
    counted inside ``grid`` (default: the paper's)."""
    info = read_composite_info(root)
    movers = {str(s.get("name")): bool(s.get("movers")) for s in info["sequences"]}
    scores = score_predictions(root, predictions, grid)
    rows = [
        "| sequence | persons | scans | moving pts | TP | FP | FN | moving IoU | FP/scan in grid |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, score in scores.items():
        rows.append(_row(name, "yes" if movers.get(name) else "no", score))
    # pooled: with persons, without, and every sequence (bevmtl-eval's and semantic-kitti-api's
    # dataset-level point IoU of the split)
    for label, kind, want in (("movers", "yes", {True}), ("static", "no", {False})):
        part = {k: v for k, v in scores.items() if movers.get(k) in want}
        if part:
            rows.append(_row(label, kind, total_score(part)))
    rows.append(_row("all", "both", total_score(scores)))
    return "\n".join(rows)


@cli_errors("bevmtl-composite")
def main(argv: list[str] | None = None) -> int:
    """Run ``bevmtl-composite``; returns the exit status (argument errors exit with status 2)."""
    args = build_parser().parse_args(argv)
    if args.command == "build":
        if Path(args.root).exists() and not args.overwrite:  # before any source is read
            raise BEVMTLError(f"{args.root} already exists (pass --overwrite to replace it)")
        try:
            info = build_real_composite(
                args.root,
                args.shared,
                seed=args.seed,
                num_sequences=args.sequences,
                overwrite=args.overwrite,
            )
        except FileExistsError as err:
            raise BEVMTLError(
                f"{args.root} already exists (pass --overwrite to replace it)"
            ) from err
        for seq in info["sequences"]:
            moving = [s["moving_points"] for s in seq["scans"]]
            speeds = [o["speed_mps"] for o in seq["objects"] if o["moving"]]
            cars = sum(not o["moving"] for o in seq["objects"])
            print(
                f"{args.root}/sequences/{seq['name']}: {len(moving)} scans, moving points per "
                f"scan {moving}, {len(speeds)} persons at {speeds} m/s, {cars} parked cars",
                flush=True,
            )
        print(f"wrote {len(info['sequences'])} sequences and composite.json to {args.root}")
    else:
        grid = score_grid(args.ckpt, args.grid)
        x, y = grid.x_range, grid.y_range
        print(
            f"false positives counted inside x {x[0]:g}..{x[1]:g} m, y {y[0]:g}..{y[1]:g} m "
            f"({grid.shape[0]} x {grid.shape[1]} cells of {grid.resolution:g} m)"
        )
        print(score_table(args.root, args.predictions, grid))
    return 0


if __name__ == "__main__":
    sys.exit(main())
