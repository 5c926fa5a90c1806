"""The main job on the built-in synthetic default (``python3 dev.py run``).

Until the training system lands this job exercises the whole data layer end to end: it generates
a synthetic LiDAR sequence in the SemanticKITTI layout (or reads ``--data``), builds every window
of T scans, motion-compensates and rasterises it exactly as training will, and writes BEV
pictures (paper Fig. 1 style: frames t, t-1, t-2 as red, green, blue; next to it the motion
labels) plus a ``summary.json`` with per-window statistics.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.labels import IGNORE, MOVING
from bevmtl.data.semantickitti import SemanticKITTIIndex
from bevmtl.fileio import atomic_write_text
from bevmtl.viz import frames_rgb, mask_rgb, save_png

log = logging.getLogger("bevmtl.main")


def _synthetic_root(out: Path, frames: int, seed: int) -> Path:
    """Generate (or reuse, when its config matches) the synthetic default under ``out``."""
    from dataclasses import asdict

    from bevmtl.data.synth import SynthConfig, generate_dataset

    cfg = SynthConfig(num_sequences=1, num_frames=frames, seed=seed)
    root = out / "synthetic"
    stamp = root / "synth_config.json"
    wanted = json.dumps(asdict(cfg), sort_keys=True)
    if stamp.exists() and stamp.read_text() == wanted:
        log.info("reusing synthetic data in %s", root)
        return root
    t0 = time.perf_counter()
    generate_dataset(root, cfg, overwrite=True)
    atomic_write_text(stamp, wanted)
    log.info("generated %d synthetic scans in %.1f s -> %s", frames, time.perf_counter() - t0, root)
    return root


def run(
    out: Path,
    data: Path | None,
    frames: int,
    seed: int,
    num_frames: int,
    pictures: int,
    poses_file: str = "poses.txt",
) -> dict[str, Any]:
    """Run the job; returns the summary that is also written to ``out/summary.json``."""
    out.mkdir(parents=True, exist_ok=True)
    root = data if data is not None else _synthetic_root(out, frames, seed)
    names = sorted(p.name for p in (root / "sequences").iterdir() if p.is_dir())
    index = SemanticKITTIIndex(
        root,
        split="all",
        splits={"all": names},
        num_frames=num_frames,
        poses_file=poses_file,
        require_labels=False,
    )
    enc = BEVEncoder()
    rows = []
    encoded = []
    t_total = 0.0
    for k in range(len(index)):
        window = index[k]
        t0 = time.perf_counter()
        sample = enc.encode_window(window)
        t_total += time.perf_counter() - t0
        moving = int((sample.motion == MOVING).sum()) if sample.motion is not None else None
        ignored = float((sample.motion == IGNORE).mean()) if sample.motion is not None else None
        rows.append(
            {
                "sequence": window.sequence,
                "frame": window.frame_ids[0],
                "points": len(window.frames[0].points),
                "points_in_grid": int((sample.cells >= 0).sum()),
                "moving_cells": moving,
                "ignore_fraction": ignored,
                "padded": list(window.padded),
            }
        )
        encoded.append((window.sequence, window.frame_ids[0], sample, moving or 0))
    # Pictures: prefer full (unpadded) windows with the most moving cells.
    full = [e for e in encoded if not any(e[2].padded)] or encoded
    chosen = sorted(full, key=lambda e: -e[3])[:pictures]
    written = []
    for seq, frame, sample, _ in sorted(chosen, key=lambda e: (e[0], e[1])):
        image = frames_rgb(sample.bev)
        if sample.motion is not None:
            gap = np.full((image.shape[0], 8, 3), 255, dtype=np.uint8)
            image = np.concatenate([image, gap, mask_rgb(sample.motion)], axis=1)
        written.append(str(save_png(out / f"bev_{seq}_{frame:06d}.png", image)))
    summary: dict[str, Any] = {
        "data": str(root),
        "windows": len(index),
        "num_frames": num_frames,
        "grid": enc.grid.to_dict(),
        "channels": list(enc.channels),
        "preprocess_ms_per_window": 1e3 * t_total / max(1, len(index)),
        "pictures": written,
        "per_window": rows,
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def _report(summary: dict[str, Any], path: Path) -> str:
    per = summary["per_window"]
    moving = [r["moving_cells"] for r in per if r["moving_cells"] is not None]
    lines = [
        f"data: {summary['data']}",
        f"windows: {summary['windows']} (T={summary['num_frames']}), grid "
        f"{summary['grid']['shape']}, channels {summary['channels']}",
        f"points per scan: {np.mean([r['points'] for r in per]):.0f} mean, "
        f"{np.mean([r['points_in_grid'] for r in per]):.0f} in the grid",
    ]
    if moving:
        lines.append(
            f"moving cells per window: {np.mean(moving):.0f} mean; "
            f"{sum(m == 0 for m in moving)} windows without motion"
        )
    lines.append(f"preprocessing: {summary['preprocess_ms_per_window']:.1f} ms per window")
    lines += [f"picture: {p}" for p in summary["pictures"]]
    lines.append(f"summary: {path}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bevmtl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("outputs/main"), help="output folder")
    ap.add_argument("--data", type=Path, help="SemanticKITTI root instead of the synthetic default")
    ap.add_argument(
        "--poses-file", default="poses.txt", help="poses file name inside each sequence"
    )
    ap.add_argument("--frames", type=int, default=40, help="synthetic scans to generate")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-frames", type=int, default=3, help="window length T")
    ap.add_argument("--pictures", type=int, default=3, help="BEV pictures to write")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    summary = run(
        args.out, args.data, args.frames, args.seed, args.num_frames, args.pictures, args.poses_file
    )
    print(_report(summary, args.out / "summary.json"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
