"""``bevmtl-composite``: build the real-scan composite validation set, score predictions on it.

Example::

    bevmtl-composite build data/real_composite --seed 0 --sequences 4
    bevmtl-eval ckpt_path=X.ckpt data=real_composite split=val predictions_dir=preds
    bevmtl-composite score data/real_composite preds
    bevmtl-composite runs data/real_composite multirun/ablation/2026-12-17_10-00-00
    bevmtl-composite runs data/real_composite outputs/s0 outputs/s1 outputs/s2 --ensemble out

``build`` writes ``ROOT/sequences/NN`` (00 .. N-1 with walking persons and parked cars, N .. 2N-1
the same scans without persons) and ``ROOT/composite.json`` from the real scans under ``--shared``
(default ``../shared/data``, relative to the current directory; see
``bevmtl.data.real_composite``). ``score`` prints per sequence the point-level moving IoU and the
false-positive points per scan inside a BEV grid: the paper's, ``--grid NAME`` (conf/grid) or
the one a checkpoint was trained on (``--ckpt``). ``runs`` does both for training runs: each
run folder's best checkpoint (``checkpoints/best*.ckpt``) predicts the composite (files under
``RUN/real_composite/``) and is scored inside its own grid; the summary goes to
``RUN/real_composite.json`` (``REAL_METRICS``), which ``bevmtl-report`` adds to the run's
metrics, so a sweep's table and its ``--aggregate seed`` means carry the real-scan figures. A
sweep folder (numbered run folders) stands for its runs; a run without a best checkpoint (it
failed) is listed and skipped. ``runs --ensemble OUT`` scores one ensemble of all the runs'
best checkpoints instead (``bevmtl.models.ensemble``), into ``OUT``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bevmtl.cli.common import TTA_MODES, cli_errors, parse_decode_options
from bevmtl.data.real_composite import (
    CompositeScore,
    build_real_composite,
    read_composite_info,
    score_predictions,
    total_score,
)
from bevmtl.errors import BEVMTLError
from bevmtl.fileio import atomic_write_text
from bevmtl.geometry import BEVGrid

if TYPE_CHECKING:
    from bevmtl.checkpoint import CheckpointPaths

__all__ = [
    "REAL_METRICS",
    "build_parser",
    "evaluate_on_composite",
    "format_scores",
    "main",
    "real_metrics",
    "score_ensemble",
    "score_runs",
]

#: A run folder's file of real-composite figures (``real_metrics``), read by ``bevmtl-report``.
REAL_METRICS = "real_composite.json"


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
    r = sub.add_parser(
        "runs",
        help=f"predict and score with training runs' best checkpoints; writes RUN/{REAL_METRICS}",
    )
    r.add_argument("root", help="the composite root")
    r.add_argument(
        "runs", nargs="+", help="training output folders (with checkpoints/) or multirun sweeps"
    )
    r.add_argument(
        "--tta",
        choices=TTA_MODES,
        default="none",
        help="test-time augmentation of the predictions (bevmtl-eval tta=; default none)",
    )
    r.add_argument(
        "--decode",
        action="append",
        default=[],
        metavar="TASK.OPTION=VALUE",
        help="score at another operating point (repeatable; bevmtl-eval +decode.TASK.OPTION=), "
        "e.g. TASK.threshold=0.9; recorded in RUN/" + REAL_METRICS,
    )
    r.add_argument(
        "--ensemble",
        metavar="OUT",
        type=Path,
        default=None,
        help="score one ensemble of all the runs' best checkpoints instead (their outputs "
        f"averaged); predictions and {REAL_METRICS} go to OUT",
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


def _movers(root: str | os.PathLike[str]) -> dict[str, bool]:
    """Sequence name -> whether persons walk in it (composite.json)."""
    info = read_composite_info(root)
    return {str(s.get("name")): bool(s.get("movers")) for s in info["sequences"]}


def score_table(root: str, predictions: str, grid: BEVGrid | None = None) -> str:
    """The markdown table of ``score_predictions`` per sequence, then pooled; false positives
    counted inside ``grid`` (default: the paper's)."""
    return format_scores(root, score_predictions(root, predictions, grid))


def format_scores(root: str | os.PathLike[str], scores: Mapping[str, CompositeScore]) -> str:
    """The markdown table of per-sequence ``scores`` of the composite at ``root``: a row per
    sequence, then pooled over those with persons, those without, and all."""
    movers = _movers(root)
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


def evaluate_on_composite(
    ckpt: CheckpointPaths,
    root: str | os.PathLike[str],
    out: str | os.PathLike[str],
    overrides: Sequence[str] = (),
    decode: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, CompositeScore]:
    """Predict every sequence of the composite at ``root`` with ``ckpt`` (``bevmtl-eval``:
    metrics and ``.label`` files under ``out/predictions``) and score the predictions, false
    positives counted inside the checkpoint's own BEV grid; per sequence, as ``score_predictions``.
    ``overrides``: more ``bevmtl-eval`` overrides (``tta=mirror``, ``+decode.<task>.<option>=``);
    ``decode``: task -> decode option -> value, set on the config as it is (no Hydra parsing of
    the values), then cast by each task's ``set_decode_options``. Several checkpoints predict
    as one ensemble (``bevmtl.models.ensemble``).
    """
    from omegaconf import open_dict

    from bevmtl.checkpoint import task_options
    from bevmtl.cli.eval import eval_config, evaluate

    cfg = eval_config(
        ckpt,
        [
            "data=real_composite",
            f"data.root={root}",
            f"paths.output_dir={out}",
            "split=val",
            *overrides,
        ],
    )
    if decode:
        with open_dict(cfg):
            cfg.decode = task_options(decode, "--decode")
    holder: dict[str, Any] = {}
    evaluate(cfg, keep=holder)  # its data module carries the checkpoint's grid
    grid = holder["datamodule"].grid
    return score_predictions(root, Path(out) / "predictions", grid)


def real_metrics(
    root: str | os.PathLike[str], scores: Mapping[str, CompositeScore]
) -> dict[str, float]:
    """The run-level figures of per-sequence ``scores``: moving point IoU and recall (pooled
    over the sequences with persons: the walkers and the background's own road user) and
    false-positive points per scan inside the grid (over the twins without persons, and over
    all)."""
    movers = _movers(root)
    walk = total_score({k: v for k, v in scores.items() if movers.get(k)})
    still = total_score({k: v for k, v in scores.items() if not movers.get(k)})
    every = total_score(scores)
    found = walk.tp + walk.fn
    return {
        "real/moving_iou": walk.moving_iou,
        "real/recall": walk.tp / found if found else float("nan"),
        "real/fp_per_scan": every.fp_per_scan,
        "real/static_fp_per_scan": still.fp_per_scan,
    }


def _best_checkpoint(run: Path) -> Path | None:
    """The run's best checkpoint: the ``best_model_path`` its ``metrics.json`` records where
    that file exists, else ``checkpoints/best*.ckpt`` (the newest where several)."""
    try:
        recorded = json.loads((run / "metrics.json").read_text(encoding="utf-8"))
        best = Path(str(recorded["best_model_path"]))
        if best.is_file():
            return best
    except (OSError, ValueError, TypeError, KeyError):
        pass  # no record of it (a run still going, an older run): look for the file
    found = sorted((run / "checkpoints").glob("best*.ckpt"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def _run_folders(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Run folders: a folder with ``checkpoints/`` is a run; else its numbered subfolders are
    (a Hydra multirun sweep), in job order."""
    runs: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if not path.is_dir():
            raise BEVMTLError(f"{path}: no such run or sweep folder")
        if (path / "checkpoints").is_dir():
            runs.append(path)
            continue
        jobs = sorted(
            (p for p in path.iterdir() if p.is_dir() and p.name.isdigit()),
            key=lambda p: int(p.name),
        )
        if not jobs:
            raise BEVMTLError(
                f"{path}: neither a training run (no checkpoints/) nor a sweep (no numbered runs)"
            )
        runs.extend(jobs)
    return runs


def _score_into(
    folder: Path,
    ckpt: CheckpointPaths,
    root: str | os.PathLike[str],
    tta: str,
    decode: dict[str, dict[str, Any]],
    source: Mapping[str, Any],
) -> dict[str, float]:
    """Predict the composite with ``ckpt`` (predictions under ``folder/real_composite``), and
    write its ``real_metrics`` with ``source`` (which checkpoints) and the settings to
    ``folder/real_composite.json`` (atomically); returns the metrics."""
    scores = evaluate_on_composite(ckpt, root, folder / "real_composite", [f"tta={tta}"], decode)
    metrics = real_metrics(root, scores)
    record = {**metrics, **source, "composite": str(root), "tta": tta, "decode": decode}
    atomic_write_text(folder / REAL_METRICS, json.dumps(record, indent=2) + "\n")
    return metrics


def score_ensemble(
    root: str | os.PathLike[str],
    runs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    tta: str = "none",
    decode: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, float]:
    """Predict and score the composite at ``root`` with one ensemble of every run's best
    checkpoint (``bevmtl.models.ensemble``; the first run's decode options, unless
    ``decode``); predictions under ``out/real_composite``, the ``real_metrics`` with the
    checkpoints and settings in ``out/real_composite.json``. ``BEVMTLError`` for a run without
    a best checkpoint or fewer than two runs."""
    from bevmtl.checkpoint import task_options

    read_composite_info(root)
    decode = task_options(decode, "--decode")
    ckpts = []
    for run in _run_folders(runs):
        ckpt = _best_checkpoint(run)
        if ckpt is None:
            raise BEVMTLError(f"{run}: no best checkpoint for the ensemble")
        ckpts.append(ckpt)
    if len(ckpts) < 2:
        raise BEVMTLError(f"--ensemble needs at least two runs, got {len(ckpts)}")
    source = {"checkpoints": [str(c) for c in ckpts]}
    return _score_into(Path(out), ckpts, root, tta, decode, source)


def score_runs(
    root: str | os.PathLike[str],
    runs: Sequence[str | os.PathLike[str]],
    tta: str = "none",
    decode: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[tuple[Path, dict[str, float] | str]]:
    """Predict and score the composite at ``root`` with each run's best checkpoint (``tta``:
    its test-time augmentation, ``none`` or ``mirror``; ``decode``: task -> decode option ->
    value, an operating point other than the checkpoint's); write each run's ``real_metrics``
    to ``RUN/real_composite.json`` (atomically, with the settings it was scored at) and return
    them, or for a run that could not be scored (no best checkpoint, a checkpoint that does not
    load, a decode option it lacks) why."""
    from bevmtl.checkpoint import task_options

    read_composite_info(root)  # a missing or unbuilt composite fails before any model is loaded
    decode = task_options(decode, "--decode")
    done: list[tuple[Path, dict[str, float] | str]] = []
    for run in _run_folders(runs):
        ckpt = _best_checkpoint(run)
        if ckpt is None:
            done.append((run, "no best checkpoint"))
            continue
        try:
            metrics = _score_into(run, ckpt, root, tta, decode, {"checkpoint": str(ckpt)})
        except BEVMTLError as err:  # one bad run does not stop the sweep's others
            done.append((run, " ".join(str(err).split())))
            continue
        done.append((run, metrics))
    return done


@cli_errors("bevmtl-composite")
def main(argv: list[str] | None = None) -> int:
    """Run ``bevmtl-composite``; returns the exit status (argument errors exit with status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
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
                f"scan {moving}, {len(speeds)} persons at {speeds} m/s, {cars} parked cars, "
                f"{len(info['background_movers'])} real mover in the background",
                flush=True,
            )
        print(f"wrote {len(info['sequences'])} sequences and composite.json to {args.root}")
    elif args.command == "runs":
        decode = parse_decode_options(args.decode, parser.error)  # before the table starts
        print("| run | moving IoU | moving recall | FP/scan in grid | FP/scan, no persons |")
        print("|---|---|---|---|---|")
        scored: list[tuple[Path, dict[str, float] | str]]
        if args.ensemble is not None:
            scored = [
                (
                    args.ensemble,
                    score_ensemble(args.root, args.runs, args.ensemble, args.tta, decode),
                )
            ]
        else:
            scored = score_runs(args.root, args.runs, args.tta, decode)
        for run, m in scored:
            if isinstance(m, str):
                print(f"| {run} | skipped: {m} | | | |", flush=True)
                continue
            print(
                f"| {run} | {_fmt(m['real/moving_iou'])} | {_fmt(m['real/recall'])} | "
                f"{_fmt(m['real/fp_per_scan'], 1)} | {_fmt(m['real/static_fp_per_scan'], 1)} |",
                flush=True,
            )
        where = args.ensemble if args.ensemble is not None else "each scored run folder"
        print(f"wrote {REAL_METRICS} into {where}")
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
