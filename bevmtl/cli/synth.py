"""``bevmtl-synth``: write the synthetic SemanticKITTI-layout dataset.

Example::

    bevmtl-synth data/synth --sequences 4 --frames 200 --seed 7
    bevmtl-synth /tmp/tiny --frames 5 --set num_azimuth=512 --set quiet_length=2

Writes ``ROOT/sequences/NN/{velodyne,labels,boxes}/``, ``poses.txt``, ``calib.txt`` per sequence
and ``ROOT/synth_config.json`` (see ``bevmtl.data.synth``). Quiet stretches are shortened to at
most half of a short sequence (``SynthConfig.quiet_frames``). Without ``--overwrite``, sequence
folders that already exist are an error (exit 2) reported before anything is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bevmtl.cli.common import cli_errors
from bevmtl.data.synth import SynthConfig, SynthSequenceInfo, generate_dataset, parse_overrides
from bevmtl.errors import BEVMTLError

__all__ = ["build_parser", "main"]

# flag -> SynthConfig field, for the settings changed most often
_SHORTCUTS = {
    "sequences": "num_sequences",
    "frames": "num_frames",
    "azimuth": "num_azimuth",
    "seed": "seed",
    "quiet_stretches": "quiet_stretches",
    "quiet_length": "quiet_length",
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``bevmtl-synth``."""
    p = argparse.ArgumentParser(
        prog="bevmtl-synth",
        description="Generate synthetic LiDAR sequences in the SemanticKITTI layout.",
    )
    p.add_argument("root", help="dataset root; sequences go to ROOT/sequences/NN")
    p.add_argument("--sequences", type=int, help="number of sequences (num_sequences)")
    p.add_argument("--frames", type=int, help="scans per sequence (num_frames)")
    p.add_argument("--azimuth", type=int, help="azimuth steps per scan (num_azimuth)")
    p.add_argument("--seed", type=int, help="base seed (seed)")
    p.add_argument("--quiet-stretches", type=int, help="windows without motion per sequence")
    p.add_argument("--quiet-length", type=int, help="frames per quiet window")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="any SynthConfig field, e.g. --set max_range=80 (repeatable)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing sequences")
    p.add_argument("--no-progress", action="store_true", help="print nothing per sequence")
    return p


def config_from_args(args: argparse.Namespace) -> SynthConfig:
    """``SynthConfig`` from parsed arguments; raises ``ValueError`` for a bad field or value."""
    values = parse_overrides(args.set)
    for flag, name in _SHORTCUTS.items():
        value = getattr(args, flag)
        if value is not None:
            values[name] = value
    return SynthConfig(**values)


def _report(info: SynthSequenceInfo) -> None:
    n = info.num_frames
    print(
        f"{info.path}: {n} scans, {info.num_points.mean():,.0f} points/scan, "
        f"{info.num_moving_points.mean():,.0f} moving, {info.num_objects} objects, "
        f"{info.seconds:.1f} s ({1000 * info.seconds / n:.0f} ms/scan)",
        flush=True,
    )


@cli_errors("bevmtl-synth")
def main(argv: list[str] | None = None) -> int:
    """Run ``bevmtl-synth``; returns the exit status (argument errors exit with status 2)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ValueError as err:
        parser.error(str(err))
    if not args.overwrite:  # all at once, before the first sequence is written
        seqs = Path(args.root) / "sequences"
        taken = [f"{k:02d}" for k in range(cfg.num_sequences) if (seqs / f"{k:02d}").exists()]
        if taken:
            raise BEVMTLError(
                f"{seqs}: sequences {', '.join(taken)} already exist (pass --overwrite to "
                "replace them)"
            )
    if not args.no_progress and cfg.quiet_frames < cfg.quiet_length and cfg.quiet_stretches:
        print(
            f"quiet stretches shortened to {cfg.quiet_frames} frames (at most half of "
            f"{cfg.num_frames} scans)",
            flush=True,
        )
    try:
        infos = generate_dataset(
            args.root, cfg, overwrite=args.overwrite, progress=None if args.no_progress else _report
        )
    except FileExistsError as err:  # a folder created meanwhile: a one-line error, exit 2
        raise BEVMTLError(f"{err} (pass --overwrite to replace it)") from err
    if not args.no_progress:
        n = len(infos)
        print(f"wrote {n} sequence{'s' if n != 1 else ''} to {args.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
