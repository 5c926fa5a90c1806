"""``bevmtl-infer``: stream a sequence folder through the segmenter, write official labels.

    bevmtl-infer --export outputs/export --sequence data/synthetic/sequences/16 --out preds
    bevmtl-infer --export outputs/export --precision int8_cpu --threads 2 --sequence ... --out ...
    bevmtl-infer --ckpt outputs/main/checkpoints/last.ckpt --sequence ... --out preds  # PyTorch
    bevmtl-infer --export outputs/export --backend tensorrt --precision fp16 --sequence ...

Scans are fed one at a time, in file order, with their poses (``poses.txt`` + ``calib.txt``), to
``bevmtl.infer.StreamingSegmenter``. With ``--out``, each scan's prediction goes to
``<out>/sequences/<seq>/predictions/NNNNNN.label`` (9 static / 251 moving, one per point of the
``.bin``, points outside the grid static): the layout and values ``bevmtl-eval`` writes and
semantic-kitti-api's ``evaluate_mos.py`` reads. Prints the frames per second end to end (reading,
preprocessing, network, decoding, writing) and per stage.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from bevmtl.cli.common import cli_errors
from bevmtl.data.semantickitti import SemanticKITTISequence, read_scan, write_predictions

__all__ = ["main"]


@cli_errors("bevmtl-infer")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bevmtl-infer", description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--export", type=Path, help="export folder (manifest.json + ONNX/plans)")
    src.add_argument("--ckpt", type=Path, help="bevmtl checkpoint (runs PyTorch)")
    ap.add_argument("--sequence", type=Path, required=True, help="folder .../sequences/NN")
    ap.add_argument("--out", type=Path, help="predictions root (nothing written without it)")
    ap.add_argument("--backend", default="onnxruntime", choices=("onnxruntime", "tensorrt"))
    ap.add_argument("--precision", default="fp32", help="variant of the export (fp32, int8, ...)")
    ap.add_argument("--threads", type=int, default=None, help="CPU threads for the network")
    ap.add_argument("--device", default="cpu", help="PyTorch device with --ckpt")
    ap.add_argument("--poses-file", default="poses.txt")
    ap.add_argument("--limit", type=int, default=None, help="only the first N scans")
    args = ap.parse_args(argv)

    from bevmtl.infer import StreamingSegmenter

    if args.export is not None:
        device = "cuda" if args.device == "cpu" else args.device
        seg = StreamingSegmenter.from_export(
            args.export, args.backend, args.precision, threads=args.threads, device=device
        )
        what = f"{args.precision} on {args.backend}"
    else:
        seg = StreamingSegmenter.from_checkpoint(
            args.ckpt, device=args.device, threads=args.threads
        )
        what = f"PyTorch on {args.device}"
    seq = SemanticKITTISequence(args.sequence, poses_file=args.poses_file)
    poses = seq.poses
    n = len(seq) if args.limit is None else min(len(seq), args.limit)
    stages: dict[str, list[float]] = {"read": [], "write": [], "total": []}
    moving = points = 0
    t_all = time.perf_counter()
    for i in range(n):
        t0 = time.perf_counter()
        scan = read_scan(seq.scan_path(i))  # every point of the file, non-finite ones too
        t1 = time.perf_counter()
        result = seg.step(scan, poses[i])
        t2 = time.perf_counter()
        if args.out is not None:
            name = f"{seq.frame_ids[i]:06d}.label"
            write_predictions(
                args.out / "sequences" / seq.name / "predictions" / name, result.moving
            )
        t3 = time.perf_counter()
        stages["read"].append((t1 - t0) * 1e3)
        stages["write"].append((t3 - t2) * 1e3)
        stages["total"].append((t3 - t0) * 1e3)
        for k, v in result.timings_ms.items():
            stages.setdefault(k, []).append(v)
        moving += int(result.moving.sum())
        points += len(result.moving)
    wall = time.perf_counter() - t_all
    print(f"{seq.path}: {n} scans, {what}; {moving} of {points} points moving")
    if n:
        print(f"  end to end: {n / wall:.1f} frames/s ({1e3 * wall / n:.1f} ms per scan)")
        for k in ("read", "preprocess", "model", "decode", "write"):
            if stages.get(k):
                print(f"  {k:<10s} median {statistics.median(stages[k]):7.2f} ms")
    if args.out is not None:
        print(f"  predictions: {args.out / 'sequences' / seq.name / 'predictions'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
