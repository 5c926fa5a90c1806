"""``bevmtl-infer``: stream a sequence folder through the model's tasks, write their predictions.

    bevmtl-infer --export outputs/export --sequence data/synthetic/sequences/16 --out preds
    bevmtl-infer --export outputs/export --precision int8_cpu --threads 2 --sequence ... --out ...
    bevmtl-infer --ckpt outputs/main/checkpoints/last.ckpt --sequence ... --out preds  # PyTorch
    bevmtl-infer --ckpt run0/best.ckpt run1/best.ckpt run2/best.ckpt --sequence ... --out preds
    bevmtl-infer --export outputs/export --backend tensorrt --precision fp16 --sequence ...

Scans are fed one at a time, in file order, with their poses (``poses.txt`` + ``calib.txt``), to
``bevmtl.infer.StreamingPredictor``; with ``--poses odometry`` no poses are read (nor
``calib.txt``): the predictor estimates them by LiDAR odometry (KISS-ICP, ``pip install
"bevmtl[odometry]"``). With ``--out``, every task writes each scan's prediction
files under ``<out>/sequences/<seq>/`` (``Task.write_predictions``, the files ``bevmtl-eval``
writes): the motion task ``predictions/NNNNNN.label`` (9 static / 251 moving, one per point of
the ``.bin``, points outside the grid or non-finite static; what semantic-kitti-api's
``evaluate_mos.py`` reads), the detection task ``detections/NNNNNN.txt``, a plugin task its own
folder. Prints the frames per second end to
end (reading, preprocessing, network, decoding, writing) and per stage.

Bad input. The sequence folder, its poses (one per scan, rigid) and calibration are checked
before the model is loaded or any prediction is written, and so (with ``--on-error stop``) is
the size of every scan file. A scan that still fails (a corrupt file, a scan without a finite
point) is handled by ``--on-error``:

* ``stop`` (default): one-line error, exit 2; the predictions written so far stay, and the
  summary says the run is incomplete and which scan stopped it.
* ``skip``: the scan gets no prediction file (a stale one from an earlier run is removed) and is
  listed in the summary with the reason; the run goes on. The stream keeps its history: the
  next window's past frames are the last good scans, as ``load_window`` builds windows across a
  gap in the file numbering (the poses still compensate them; only the time step grows), rather
  than restarting with padded frames.

With ``--out``, ``<out>/sequences/<seq>/infer_summary.json`` (beside ``predictions/``, where
``evaluate_mos.py`` does not look) is written atomically when the run starts (``completed:
false``) and when it ends or stops: scans done, skipped (file, reason), the failure, and
``completed`` (also when a setup check fails: the run is then recorded as not complete).
``<out>/sequences/<seq>/infer.complete`` is written only when every scan was processed
(``completed: true``; skipped scans are listed), and removed when a run starts.

Several ``--ckpt`` files run as one ensemble (``bevmtl.models.ensemble.ModelEnsemble``: every
task averages the models' outputs, the motion task their probabilities; the first file's decode
options apply), for models trained on the same grid, channels and frames.

``--trust-target NAME`` (repeatable, with ``--ckpt``) lets ``bevmtl.checkpoint`` build one more
``_target_`` from the checkpoint than its allow-list (``trusted_targets``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from bevmtl.cli.common import TTA_MODES, cli_errors, parse_decode_options
from bevmtl.data.semantickitti import (
    DataError,
    SemanticKITTISequence,
    read_scan,
)
from bevmtl.errors import BEVMTLError
from bevmtl.fileio import atomic_write_text

__all__ = ["COMPLETE_NAME", "SUMMARY_NAME", "main"]

#: The run summary, in ``<out>/sequences/<seq>/``.
SUMMARY_NAME = "infer_summary.json"
#: The completion marker, in ``<out>/sequences/<seq>/``; present only after a completed run.
COMPLETE_NAME = "infer.complete"


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _entry(seq: SemanticKITTISequence, i: int, err: BaseException) -> dict[str, Any]:
    """A scan that was skipped or stopped the run, for the summary."""
    return {
        "frame": f"{seq.frame_ids[i]:06d}",
        "file": str(seq.scan_path(i)),
        "reason": _one_line(err),
    }


def _check_scan_files(seq: SemanticKITTISequence, n: int) -> None:
    """``DataError`` for the first of the first ``n`` scans whose size cannot be a scan (one
    ``stat`` per file: no scan is read)."""
    for i in range(n):
        path = seq.scan_path(i)
        try:
            size = path.stat().st_size
        except OSError as err:
            raise DataError(f"{path}: cannot read scan file ({err})") from err
        if size == 0 or size % 16:
            raise DataError(
                f"{path}: size {size} bytes is not a positive multiple of 16 (4 float32 per "
                "point: x, y, z, remission); the file is truncated or not a velodyne scan "
                "(--on-error skip would skip it)"
            )


class _Summary:
    """What the run did, written to ``SUMMARY_NAME`` (atomically) when it starts and ends.

    Args:
        sequence: the ``--sequence`` folder (``.../sequences/NN``).
        out: the ``--out`` root.
        info: run settings recorded as they are (model, runtime, policy).
    """

    def __init__(self, sequence: Path, out: Path, **info: Any) -> None:
        self.dir = out / "sequences" / sequence.name
        self.predictions = self.dir / "predictions"
        self.skipped: list[dict[str, Any]] = []
        self.data: dict[str, Any] = {
            "sequence": sequence.name,
            "sequence_path": str(sequence),
            "predictions": str(self.predictions),
            **info,
            "scans_total": None,  # known once the sequence is read
            "scans_done": 0,
            "scans_skipped": 0,
            "skipped": self.skipped,
            "failed": None,
            "dropped_points": 0,
            "completed": False,
        }

    def start(self) -> None:
        """Remove an earlier run's completion marker; record this run as not complete."""
        (self.dir / COMPLETE_NAME).unlink(missing_ok=True)
        self.write()

    def write(self) -> None:
        self.data["scans_skipped"] = len(self.skipped)
        atomic_write_text(self.dir / SUMMARY_NAME, json.dumps(self.data, indent=2) + "\n")

    def fail(self, entry: dict[str, Any]) -> None:
        self.data["failed"] = entry
        self.write()

    def finish(self) -> None:
        self.data["completed"] = True
        self.write()
        done, total = self.data["scans_done"], self.data["scans_total"]
        atomic_write_text(
            self.dir / COMPLETE_NAME,
            f"completed: {done} of {total} scans predicted, {len(self.skipped)} skipped "
            f"(see {SUMMARY_NAME})\n",
        )


def _segmenter(args: argparse.Namespace) -> tuple[Any, str]:
    """The segmenter ``--export`` / ``--ckpt`` name, and what runs it (for the report)."""
    from bevmtl.infer import StreamingPredictor

    if args.export is not None:
        device = "cuda" if args.device == "cpu" else args.device
        seg = StreamingPredictor.from_export(
            args.export,
            args.backend,
            args.precision,
            threads=args.threads,
            device=device,
            trusted_targets=args.trust_target,
        )
        return seg, f"{args.precision} on {args.backend}"
    seg = StreamingPredictor.from_checkpoint(
        args.ckpt,
        device=args.device,
        threads=args.threads,
        trusted_targets=args.trust_target,
        tta=args.tta,
    )
    views = f", test-time augmentation {args.tta}" if args.tta != "none" else ""
    members = f", an ensemble of {len(args.ckpt)}" if len(args.ckpt) > 1 else ""
    return seg, f"PyTorch on {args.device}{members}{views}"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bevmtl-infer", description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--export", type=Path, help="export folder (manifest.json + ONNX/plans)")
    src.add_argument(
        "--ckpt",
        type=Path,
        nargs="+",
        help="bevmtl checkpoint (runs PyTorch); several: one ensemble that averages them",
    )
    ap.add_argument(
        "--trust-target",
        action="append",
        default=[],
        metavar="NAME",
        help="also build this _target_ from the checkpoint's (or export manifest's) model "
        "config (repeatable; only for files you trust)",
    )
    ap.add_argument("--sequence", type=Path, required=True, help="folder .../sequences/NN")
    ap.add_argument("--out", type=Path, help="predictions root (nothing written without it)")
    ap.add_argument("--backend", default="onnxruntime", choices=("onnxruntime", "tensorrt"))
    ap.add_argument("--precision", default="fp32", help="variant of the export (fp32, int8, ...)")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads for the network")
    ap.add_argument("--device", default="cpu", help="PyTorch device with --ckpt")
    ap.add_argument("--poses-file", default="poses.txt")
    ap.add_argument(
        "--poses",
        choices=("file", "odometry"),
        default="file",
        help="pose source: the --poses-file (default) or LiDAR odometry (KISS-ICP) on the scans",
    )
    ap.add_argument("--limit", type=int, default=None, help="only the first N scans")
    ap.add_argument(
        "--decode",
        action="append",
        default=[],
        metavar="TASK.OPTION=VALUE",
        help="change a task's decode option, its operating point (repeatable), e.g. "
        "TASK.threshold=0.8; each task lists its own (Task.decode_options)",
    )
    ap.add_argument(
        "--tta",
        choices=TTA_MODES,
        default="none",
        help="with --ckpt: test-time augmentation, none (default), mirror (each window and its "
        "mirror image, y -> -y, averaged: twice the network's time), shift (and the window "
        "moved by one cell: twice) or mirror_shift (all four: four times); an export has its "
        "own in its graph (bevmtl-export tta=)",
    )
    ap.add_argument(
        "--on-error",
        choices=("stop", "skip"),
        default="stop",
        help="a scan that cannot be read or has no finite point: stop the run (default) or "
        "skip the scan and go on (recorded in the summary)",
    )
    return ap


@cli_errors("bevmtl-infer")
def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.limit is not None and args.limit < 0:
        ap.error(f"--limit must be >= 0, got {args.limit}")
    if args.export is not None and args.tta != "none":
        ap.error("--tta applies to --ckpt; an export's graph has its own (bevmtl-export tta=)")
    decode = parse_decode_options(args.decode, ap.error)
    summary = None
    if args.out is not None:
        summary = _Summary(
            args.sequence,
            args.out,
            model=str(args.export) if args.export else ", ".join(map(str, args.ckpt)),
            poses="odometry (KISS-ICP)" if args.poses == "odometry" else args.poses_file,
            on_error=args.on_error,
            history_after_skip="kept",
        )
        summary.start()
    seq: SemanticKITTISequence | None = None
    i = -1
    try:
        # The cheap checks first: no model is loaded and no prediction written for a sequence
        # that cannot run.
        seq = SemanticKITTISequence(args.sequence, poses_file=args.poses_file)
        if args.poses == "odometry":
            from bevmtl.data.odometry import require_kiss_icp

            require_kiss_icp()  # the install hint before the model is loaded
            poses = None
        else:
            poses = seq.poses  # poses.txt (a rigid pose per scan) and calib.txt, checked here
        n = len(seq) if args.limit is None else min(len(seq), args.limit)
        if summary is not None:
            summary.data["scans_total"] = n
        if args.on_error == "stop":
            _check_scan_files(seq, n)
        seg, what = _segmenter(args)
        from bevmtl.checkpoint import apply_decode_options

        apply_decode_options(seg.model, decode, "--decode")
        if summary is not None:
            summary.data["runtime"] = what
        stages: dict[str, list[float]] = {"read": [], "write": [], "total": []}
        points = done = dropped = 0
        skipped: list[dict[str, Any]] = summary.skipped if summary is not None else []
        t_all = time.perf_counter()
        for i in range(n):
            t0 = time.perf_counter()
            try:
                scan = read_scan(seq.scan_path(i))  # every point of the file, non-finite too
                t1 = time.perf_counter()
                # the stream is unchanged where it raises; no pose: the odometry estimates it
                result = seg.step(scan, None if poses is None else poses[i])
            except BEVMTLError as err:
                if args.on_error == "stop":
                    raise
                skipped.append(_entry(seq, i, err))
                print(f"bevmtl-infer: skipped: {skipped[-1]['reason']}", file=sys.stderr)
                if summary is not None:  # no prediction of an earlier run may stay for it
                    for stale in summary.dir.glob(f"*/{seq.frame_ids[i]:06d}.*"):
                        stale.unlink(missing_ok=True)
                continue
            t2 = time.perf_counter()
            if summary is not None:
                meta = {"sequence": seq.name, "frame": seq.frame_ids[i]}
                seg.write(result, meta, args.out)
            done += 1
            dropped += result.dropped
            t3 = time.perf_counter()
            stages["read"].append((t1 - t0) * 1e3)
            stages["write"].append((t3 - t2) * 1e3)
            stages["total"].append((t3 - t0) * 1e3)
            for k, v in result.timings_ms.items():
                stages.setdefault(k, []).append(v)
            points += len(result.cells)
            if summary is not None:
                summary.data.update(scans_done=done, dropped_points=dropped)
    except BaseException as err:
        if summary is not None:
            if seq is not None and 0 <= i < len(seq):
                summary.fail(_entry(seq, i, err))
            else:  # before the first scan: the file the message names
                summary.fail({"frame": None, "file": None, "reason": _one_line(err)})
        raise
    if summary is not None:
        summary.finish()
    wall = time.perf_counter() - t_all
    print(f"{seq.path}: {done} scans ({points} points), {what}; tasks {', '.join(seg.tasks)}")
    if done:
        print(f"  end to end: {done / wall:.1f} frames/s ({1e3 * wall / done:.1f} ms per scan)")
        for k in ("read", "odometry", "preprocess", "model", "decode", "write"):
            if stages.get(k):
                print(f"  {k:<10s} median {statistics.median(stages[k]):7.2f} ms")
    if dropped:
        print(f"  {dropped} non-finite points left out (written static)")
    if skipped:
        where = f" (listed in {summary.dir / SUMMARY_NAME})" if summary is not None else ""
        print(f"bevmtl-infer: warning: skipped {len(skipped)} of {n} scans{where}", file=sys.stderr)
    if summary is not None:
        print(f"  predictions: {summary.dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
