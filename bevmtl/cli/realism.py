"""``bevmtl-bench realism``: how close synthetic scans come to real ones.

Example::

    bevmtl-bench realism                      # default synthetic vs the shared real scans
    bevmtl-bench realism --real data/kitti/sequences/00 --synthetic data/synth/sequences/00
    bevmtl-bench realism --set num_azimuth=2170 --set dropout=0.01 --json realism.json

Without ``--synthetic`` short sequences (``--sequences``, default 8, of ``--frames``, default 6
scans; each sequence is another street and another car, so one sequence alone is a noisy
sample: three held so few cars that the vehicle remission histogram hung on their few paint
colours) are generated with the default ``SynthConfig`` (changed by ``--set FIELD=VALUE``) in a
temporary folder and pooled. Without ``--real`` the shared real folders beside the repository
are used (``../shared/data/kitti-odometry-seq00/sequences/00`` and
``../shared/data/semantickitti-seq08-pair/sequences/08``). One markdown table per real folder
is printed: statistic, synthetic value, real value, score (histogram overlap, or the relative
difference of points per scan), goal, PASS/FAIL (see ``bevmtl.data.realism``). ``--json FILE``
writes every statistic and score. A bad folder is a one-line error with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from bevmtl.cli.common import cli_errors
from bevmtl.data.realism import (
    RealismStatistics,
    compare,
    dataset_statistics,
    format_table,
    pool,
)
from bevmtl.data.synth import SynthConfig, generate_dataset, parse_overrides
from bevmtl.errors import BEVMTLError
from bevmtl.fileio import atomic_write_text

__all__ = ["DEFAULT_FRAMES", "DEFAULT_SEQUENCES", "build_parser", "default_real_dirs", "main"]

PROG = "bevmtl-bench realism"
#: Scans of each generated synthetic sequence when ``--frames`` is not given.
DEFAULT_FRAMES = 6
#: Generated synthetic sequences when ``--sequences`` is not given: each street holds a few
#: cars of one paint each, and three streets' cars scored the vehicle remission histogram
#: against SemanticKITTI's 0.776, eight 0.820 and twelve 0.825.
DEFAULT_SEQUENCES = 8
#: The shared real sequences, relative to the folder holding the repository.
_SHARED_REAL = (
    Path("shared/data/kitti-odometry-seq00/sequences/00"),
    Path("shared/data/semantickitti-seq08-pair/sequences/08"),
)


def default_real_dirs() -> list[Path]:
    """The shared real sequence folders beside the repository (or the working folder) that
    exist; empty when there are none."""
    bases = [Path(__file__).resolve().parents[2].parent, Path.cwd().resolve().parent]
    found: list[Path] = []
    for base in dict.fromkeys(bases):
        for rel in _SHARED_REAL:
            path = base / rel
            if path.is_dir() and path not in found:
                found.append(path)
        if found:
            break
    return found


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``bevmtl-bench realism``."""
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Compare synthetic LiDAR scans against real ones (histogram overlaps).",
    )
    p.add_argument(
        "--real",
        action="append",
        default=[],
        metavar="SEQ_DIR",
        help="a real sequence folder (.../sequences/NN; repeatable); default: the shared "
        "KITTI 00 and SemanticKITTI 08 folders beside the repository",
    )
    p.add_argument(
        "--synthetic",
        metavar="SEQ_DIR",
        help="a synthetic sequence folder; default: generate one with SynthConfig (and --set)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a SynthConfig field of the generated sequence, e.g. --set num_azimuth=2170",
    )
    p.add_argument(
        "--frames",
        type=int,
        help=f"scans used per folder (the first N; default all) and scans generated (default "
        f"{DEFAULT_FRAMES})",
    )
    p.add_argument(
        "--sequences",
        type=int,
        default=DEFAULT_SEQUENCES,
        help=f"synthetic sequences generated and pooled (default {DEFAULT_SEQUENCES})",
    )
    p.add_argument("--json", metavar="FILE", help="write every statistic and score to FILE")
    return p


def synth_config(
    items: list[str], frames: int | None, sequences: int = DEFAULT_SEQUENCES
) -> SynthConfig:
    """The ``SynthConfig`` of the generated data: ``sequences`` sequences of ``frames`` scans
    (default ``DEFAULT_FRAMES``) and the ``FIELD=VALUE`` overrides; ``ValueError`` for a bad
    one."""
    values = {
        "num_sequences": sequences,
        "num_frames": frames or DEFAULT_FRAMES,
        **parse_overrides(items),
    }
    cfg = SynthConfig(**values)
    cfg.validate()
    return cfg


def _synthetic_statistics(args: argparse.Namespace, cfg: SynthConfig | None) -> RealismStatistics:
    if args.synthetic is not None:
        return dataset_statistics(args.synthetic, args.frames)
    assert cfg is not None
    with tempfile.TemporaryDirectory(prefix="bevmtl-realism-") as tmp:
        generate_dataset(tmp, cfg)
        changed = ", ".join(args.set) or "defaults"
        return pool(
            [dataset_statistics(p) for p in sorted((Path(tmp) / "sequences").iterdir())],
            f"generated SynthConfig ({changed}; {cfg.num_sequences} sequences)",
        )


@cli_errors(PROG)
def main(argv: list[str] | None = None) -> int:
    """Run ``bevmtl-bench realism``; returns the exit status (bad input exits with status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        parser.error(f"--frames must be >= 1, got {args.frames}")
    if args.sequences < 1:
        parser.error(f"--sequences must be >= 1, got {args.sequences}")
    if args.synthetic is not None and args.set:
        parser.error("--set changes the generated sequence; it cannot be used with --synthetic")
    cfg = None
    if args.synthetic is None:
        try:
            cfg = synth_config(args.set, args.frames, args.sequences)
        except ValueError as err:
            parser.error(str(err))
    real_dirs = [Path(p) for p in args.real] or default_real_dirs()
    if not real_dirs:
        raise BEVMTLError(
            "no real data: the shared folders (../shared/data/...) are not beside the "
            "repository; pass --real SEQ_DIR"
        )
    reals = [dataset_statistics(p, args.frames) for p in real_dirs]  # bad folders fail first
    synthetic = _synthetic_statistics(args, cfg)
    report: dict[str, Any] = {
        "synthetic": synthetic.to_dict(),
        "synth_config": None if cfg is None else cfg.to_dict(),
        "comparisons": [],
    }
    for real in reals:
        rows = compare(synthetic, real)
        print(
            f"## {synthetic.name} ({synthetic.num_scans} scans) vs {real.name} "
            f"({real.num_scans} scans)\n"
        )
        print(format_table(rows) + "\n", flush=True)
        report["comparisons"].append({"real": real.to_dict(), "rows": [r.to_dict() for r in rows]})
    if args.json:
        text = json.dumps(report, indent=2, allow_nan=False)
        atomic_write_text(args.json, text + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
