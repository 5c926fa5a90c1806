"""``bevmtl-odometry``: LiDAR-odometry poses (KISS-ICP) for a sequence folder, and a comparison
of pose sources.

    bevmtl-odometry data/sequences/00                      # writes .../00/poses_kiss_icp.txt
    bevmtl-odometry data/sequences/00 --out poses.txt --overwrite --voxel-size 0.5
    bevmtl-odometry data/sequences/00 --compare poses_semantickitti.txt poses.txt \\
        poses_kiss_icp.txt none

Without ``--compare``, KISS-ICP registers the velodyne scans in file order and the poses are
written in the SemanticKITTI ``poses.txt`` convention (camera 0 in the first scan's camera-0
frame, ``Tr`` from ``calib.txt``), atomically; an existing file is an error (exit 2) unless
``--overwrite``. Read them with ``SemanticKITTISequence(seq, poses_file="poses_kiss_icp.txt")``
or ``bevmtl-infer --poses-file poses_kiss_icp.txt``. Needs ``pip install "bevmtl[odometry]"``.

With ``--compare REF [REF ...]`` nothing is written: a table gives, for each pose source (a
file in the folder or a path, or ``none`` for identity poses), the per-step translation [cm] and
rotation [deg] difference of its LiDAR-frame steps against the first source, and the BEV IoU of
the occupied non-ground cells (z > -1.4 m) of scan t and of scan t-1 / t-2 compensated into
frame t (``bevmtl.data.odometry.compare_pose_sources``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bevmtl.cli.common import cli_errors
from bevmtl.data.odometry import (
    DEFAULT_POSES_NAME,
    NON_GROUND_Z,
    LidarOdometry,
    OdometryError,
    PoseSourceReport,
    compare_pose_sources,
    odometry_poses,
    write_odometry_poses,
)
from bevmtl.geometry import BEVGrid

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``bevmtl-odometry``."""
    p = argparse.ArgumentParser(
        prog="bevmtl-odometry",
        description="KISS-ICP LiDAR-odometry poses for a sequence folder (SemanticKITTI "
        "poses.txt format), or a comparison of pose sources.",
    )
    p.add_argument("sequence", type=Path, help="sequence folder with velodyne/ and calib.txt")
    p.add_argument("--out", type=Path, help=f"poses file (default SEQUENCE/{DEFAULT_POSES_NAME})")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--voxel-size", type=float, default=1.0, help="map voxel [m] (default 1)")
    p.add_argument("--max-range", type=float, default=100.0, help="max range [m] (default 100)")
    p.add_argument("--min-range", type=float, default=0.0, help="min range [m] (default 0)")
    p.add_argument(
        "--threads", type=int, default=1, help="registration threads (default 1; 0: all cores)"
    )
    p.add_argument("--limit", type=int, default=None, help="only the first N scans")
    p.add_argument(
        "--compare",
        nargs="+",
        metavar="REF",
        help="compare these pose sources (files in SEQUENCE or paths, 'none' = identity) "
        "against the first one; writes nothing",
    )
    return p


def _mean_max(values: np.ndarray, digits: int) -> str:
    if not len(values):
        return "-"
    return f"{values.mean():.{digits}f} / {values.max():.{digits}f}"


def _table(reports: list[PoseSourceReport], gaps: tuple[int, ...]) -> list[str]:
    width = max(len("source"), *(len(r.name) for r in reports))
    head = f"{'source':<{width}}  {'step dt [cm] mean/max':>22}  {'step drot [deg] mean/max':>24}"
    head += "".join(f"  {f'IoU t-{g}->t':>11}" for g in gaps)
    lines = [head]
    for r in reports:
        row = f"{r.name:<{width}}  {_mean_max(r.step_translation_cm, 2):>22}"
        row += f"  {_mean_max(r.step_rotation_deg, 3):>24}"
        row += "".join(
            f"  {np.nanmean(r.iou[g]) if len(r.iou[g]) else float('nan'):>11.3f}" for g in gaps
        )
        lines.append(row)
    return lines


def _compare(args: argparse.Namespace) -> int:
    gaps = (1, 2)
    grid = BEVGrid()
    reports = compare_pose_sources(
        args.sequence, args.compare, grid=grid, gaps=gaps, limit=args.limit
    )
    n = len(reports[0].step_translation_cm) + 1
    print(
        f"{args.sequence}: {n} scans; reference {reports[0].name}; differences of the "
        f"LiDAR-frame steps; IoU of occupied non-ground cells (z > {NON_GROUND_Z:g} m), "
        f"{grid.resolution:g} m grid x {grid.x_range} y {grid.y_range}, mean over t"
    )
    for line in _table(reports, gaps):
        print(line)
    return 0


@cli_errors("bevmtl-odometry")
def main(argv: list[str] | None = None) -> int:
    """Run ``bevmtl-odometry``; returns the exit status (bad input exits with status 2)."""
    args = build_parser().parse_args(argv)
    if args.compare:
        return _compare(args)
    out = args.out if args.out is not None else args.sequence / DEFAULT_POSES_NAME
    if out.exists() and not args.overwrite:  # before minutes of registration, not after
        raise OdometryError(f"{out}: file exists (pass --overwrite to replace it)")
    odometry = LidarOdometry(
        voxel_size=args.voxel_size,
        max_range=args.max_range,
        min_range=args.min_range,
        threads=args.threads,
    )
    run = odometry_poses(args.sequence, odometry, limit=args.limit)
    write_odometry_poses(out, run, overwrite=args.overwrite)
    threads = {0: "all cores", 1: "1 thread"}.get(args.threads, f"{args.threads} threads")
    print(
        f"{run.sequence}: {len(run.frame_ids)} scans registered with KISS-ICP "
        f"({odometry.voxel_size:g} m voxels, max range {odometry.max_range:g} m, {threads}): "
        f"{run.ms_per_scan:.1f} ms per scan (median {1e3 * float(np.median(run.seconds)):.1f} ms)"
    )
    print(f"  wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
