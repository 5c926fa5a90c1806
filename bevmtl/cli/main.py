"""The main job (``python3 dev.py run``): train and evaluate LiMoSeg on the synthetic default.

1. generates the synthetic default under ``data/synthetic`` if it is absent (40 sequences of
   24 scans: 16-19 validation, the other 36 train);
2. trains LiMoSeg with ``experiment=quickstart`` (``bevmtl-train``; sized for a 2-core CPU);
3. evaluates the best checkpoint on the validation sequence (``bevmtl-eval``: metrics table,
   official ``.label`` predictions);
4. writes BEV pictures of validation windows: frames t, t-1, t-2 as red, green, blue (paper
   Fig. 1), then each task's panels (ground truth, prediction, errors);
5. where ``data/real_composite`` exists (``bevmtl-composite build``: real KITTI scans with real
   walkers pasted in), scores the checkpoint on it: moving point IoU and false positives per
   real scan inside the model's grid (``--real-composite ROOT`` for another folder).

Everything goes to ``outputs/main/`` (checkpoints, TensorBoard and CSV logs, ``metrics.md``,
``predictions/``, ``bev_*.png``). ``--seeds 0,1,2`` trains one model per seed instead
(``outputs/main/seed_<s>/``, each a whole training) and evaluates, draws and scores their
ensemble (``bevmtl.models.ensemble``) in ``outputs/main/``. Extra arguments are Hydra
overrides for training, e.g. ``python3 dev.py run trainer.max_epochs=5`` or ``python3 dev.py run
data=semantickitti data.root=/data/semantickitti experiment=limoseg``.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevmtl.cli.common import cli_errors, compose_config
from bevmtl.config import register_resolvers
from bevmtl.viz import frames_rgb, save_png, upscale

log = logging.getLogger("bevmtl.main")

DATA_KEYS = ("data", "paths.data_dir")


def _pictures(model: Any, dataset: Any, out: Path, count: int) -> list[Path]:
    """Fig.-1-style pictures of the ``count`` validation windows with the most labelled positive
    cells (``Task.report_masks``): frames t, t-1, t-2 as red, green, blue, then every task's
    panels (``Task.draw``: ground truth and prediction)."""
    from bevmtl.data.datamodule import collate_windows
    from bevmtl.tasks.base import one_sample

    model.eval()
    tasks = list(model.named_tasks())

    def decoded(sample: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        batch = collate_windows([sample])
        with torch.inference_mode():
            outputs = model(batch)
        z = batch.get("point_z")
        return batch, {
            name: task.refine(
                one_sample(task.decode(outputs[name]), 0),
                batch["point_cells"][0],
                None if z is None else z[0],
            )
            for name, task in tasks
        }

    def positives(i: int) -> int:
        batch, dec = decoded(dataset[i])
        total = 0
        for name, task in tasks:
            masks = task.report_masks(dec[name], batch, 0)
            total += int((masks[1] == 1).sum()) if masks is not None else 0
        return total

    scores = [positives(i) for i in range(len(dataset))]
    written = []
    for i in sorted(np.argsort(scores)[::-1][:count].tolist()):
        sample = dataset[i]
        _, dec = decoded(sample)
        panels = [frames_rgb(sample["bev"].numpy())]
        for name, task in tasks:
            panels += [image for _, image in task.draw(dec[name], sample).panels]
        panels = [upscale(p) for p in panels]
        gap = np.full((panels[0].shape[0], 8, 3), 255, dtype=np.uint8)
        image = np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)
        meta = sample["meta"]
        written.append(save_png(out / f"bev_{meta['sequence']}_{meta['frame']:06d}.png", image))
    return written


def _real_composite(ckpt: list[str], out: Path, root: Path) -> str:
    """Evaluate ``ckpt`` (or an ensemble of several) on the real-scan composite at ``root``
    (predictions under ``out/real_composite``) and return the score table: moving point IoU and
    false positives per scan inside the checkpoint's grid."""
    from bevmtl.cli.composite import evaluate_on_composite, format_scores

    scores = evaluate_on_composite(ckpt, root, out / "real_composite")
    return format_scores(root, scores)


def run(
    out: Path,
    overrides: list[str],
    pictures: int = 3,
    composite: Path | None = None,
    seeds: list[int] | None = None,
) -> dict[str, Any]:
    """Train, evaluate and draw (and score on the real-scan composite at ``composite``, when
    given); returns the evaluation metrics and the paths written.

    ``seeds`` (two or more): train one model per seed (``out/seed_<s>``, each a whole training
    run) and evaluate, draw and score their ensemble (``bevmtl.models.ensemble``) in ``out``.
    """
    from bevmtl.cli.eval import eval_config, evaluate
    from bevmtl.cli.train import train

    t0 = time.perf_counter()
    runs = (
        [(out, overrides)]
        if not seeds
        else [(out / f"seed_{s}", [*overrides, f"seed={s}"]) for s in seeds]
    )
    best: list[str] = []
    for folder, run_overrides in runs:
        train_cfg = compose_config(
            "train", ["experiment=quickstart", f"paths.output_dir={folder}", *run_overrides]
        )
        fit = train(train_cfg)
        if not fit.get("best_model_path"):
            raise RuntimeError(f"training wrote no checkpoint in {folder}")
        best.append(str(fit["best_model_path"]))
    t_train = time.perf_counter() - t0
    data_overrides = [o for o in overrides if o.split("=")[0].lstrip("+~").startswith(DATA_KEYS)]
    eval_cfg = eval_config(  # the grid, channels and T come from the checkpoint(s)
        best,
        [f"paths.output_dir={out}", "split=" + str(train_cfg.data.val_split), *data_overrides],
    )
    holder: dict[str, Any] = {}
    metrics = evaluate(eval_cfg, keep=holder)
    dataset = holder["datamodule"].datasets["test"]
    images = _pictures(holder["module"].model, dataset, out, pictures) if pictures else []
    real = _real_composite(best, out, composite) if composite is not None else None
    return {
        "real_composite": real,
        "metrics": metrics,
        "train_seconds": t_train,
        "total_seconds": time.perf_counter() - t0,
        "checkpoint": ", ".join(best),
        "pictures": [str(p) for p in images],
    }


def _seeds(text: str | None) -> list[int] | None:
    """``--seeds 0,1,2`` as integers (None: one run with the config's seed)."""
    if text is None:
        return None
    try:
        seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 0,1,2, got {text!r}") from None
    if len(seeds) < 2 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected two or more distinct seeds, got {text!r}")
    return seeds


@cli_errors("bevmtl-preview")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bevmtl-preview", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/main"), help="output folder")
    ap.add_argument("--pictures", type=int, default=3, help="validation pictures to draw")
    ap.add_argument(
        "--real-composite",
        type=Path,
        default=Path("data/real_composite"),
        help="score on this real-scan composite too, where it exists (bevmtl-composite build)",
    )
    ap.add_argument(
        "--seeds",
        type=_seeds,
        default=None,
        metavar="S,S,...",
        help="train one model per seed (OUT/seed_S) and evaluate their ensemble in OUT "
        "(each seed costs one training)",
    )
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for training")
    args = ap.parse_args(argv)
    if args.seeds and any(o.split("=")[0].lstrip("+~") == "seed" for o in args.overrides):
        ap.error("--seeds sets each run's seed: drop the seed= override")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    register_resolvers()
    composite = args.real_composite if (args.real_composite / "composite.json").is_file() else None
    result = run(args.out.resolve(), args.overrides, args.pictures, composite, args.seeds)
    m = result["metrics"]
    print()
    members = f" (an ensemble of seeds {args.seeds})" if args.seeds else ""
    print(
        f"LiMoSeg{members} on the synthetic validation sequence (BEV moving IoU, point moving IoU):"
    )
    for key in sorted(m):
        if "iou" in key:
            print(f"  {key:<34s} {m[key]:.4f}")
    print(f"trained in {result['train_seconds']:.0f} s, total {result['total_seconds']:.0f} s")
    print(f"checkpoint: {result['checkpoint']}")
    for p in result["pictures"]:
        print(f"picture: {p}")
    print(f"metrics table: {args.out / 'metrics.md'}")
    if result["real_composite"] is not None:
        print(f"\non real KITTI scans with real walkers pasted in ({args.real_composite}):")
        print(result["real_composite"])
    else:
        print(
            f"\nno {args.real_composite}: `bevmtl-composite build {args.real_composite} --shared "
            "DIR` (DIR holding KITTI 00 and the SemanticKITTI seq-08 pair) scores the model on "
            "real scans with real walkers"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
