"""``bevmtl-bench``: single-core preprocessing and generator figures, and model figures.

    bevmtl-bench data                 # synthetic window (generated in a temp folder)
    bevmtl-bench data --sequence DIR  # a SemanticKITTI sequence folder (labels optional)
    bevmtl-bench model                # parameters, MACs, latency, GMAC/s vs SGEMM, layer profile
    bevmtl-bench realism              # synthetic vs the real shared scans, overlap per histogram

``data`` prints, per stage, the median and 90th percentile over ``--repeat`` runs of one window
of T scans: reading the files, explicit compensation of the past scans (``compensate_window``),
rasterising one scan, the labels of frame t, and the whole window as the data pipeline runs it
(``BEVEncoder.encode_window``: compensation folded into rasterisation + labels); then the
synthetic generator's scans per second. It pins itself to one core and BLAS/OpenMP to one
thread, so the figures are single-core ones.

``model`` builds the configured model (``conf/train.yaml`` defaults, any overrides after
``--``) and prints parameters, FP32 size, GMAC per inference at the configured grid (the whole
model, its backbone and each task), batch-1 CPU latency of the whole model with 1 and 2 threads
(eager, NCHW and channels-last), the speed table (``bevmtl.export.speed``: PyTorch FP32 NCHW /
channels-last / bfloat16 autocast and onnxruntime FP32 / INT8 / INT8-CPU on ``--threads``
threads, each with its GMAC/s and its ratio to a one-thread SGEMM measured in the same
process; then onnxruntime's per-layer profile of ``--profile``: the top layers by time and the
slowest per MAC), training samples/s (every task's loss on a real batch), and data-loader
samples/s measured on its own.

``realism`` compares synthetic scans against real ones (``bevmtl.cli.realism``): histograms of
range, height, remission, points per ring and missing returns, each with an overlap score.

``multitask`` compares the inference cost (parameters, GMAC, batch-1 CPU latency) of
``experiment=multitask`` (any overrides, e.g. ``task=[detection,motion,bev_semseg]``) against
each of its tasks run alone (``<task> alone``: without the backbone where the task runs without
one), and prints the multi-task model's cost as a fraction of the single-task models' summed.

``gpu`` times the configured model on a CUDA GPU: PyTorch FP32 and FP16, and TensorRT FP32 /
FP16 engines built from its ONNX export where TensorRT is installed (``scripts/gpu_check.sh``
runs it for the LiMoSeg head, the fast head and the multi-task model at the paper's grid).

``export`` exports a checkpoint (``conf/export.yaml``; overrides as for ``bevmtl-export``) into a
temporary folder (or ``--out``) and prints the paper's Table 3 for this machine: every variant
(FP32 PyTorch, FP32/FP16/INT8 onnxruntime, TensorRT and CUDA PyTorch where present) with
every task's validation metrics, batch-1 latency (median / p90, ``--threads`` CPU threads) and
size; with ``--stream-sequence`` also the end-to-end streaming frames per second of each
onnxruntime variant (reading, preprocessing, network, decoding):

    bevmtl-bench export ckpt_path=outputs/main/checkpoints/last.ckpt export=cpu \
        data.grid.x_range=[0,25.6] data.grid.y_range=[-9.6,9.6] data.grid.resolution=0.2 \
        --threads 2 --stream-sequence data/synthetic/sequences/16
"""

from __future__ import annotations

import os

from bevmtl.cli.common import cli_errors

# One thread for BLAS/OpenMP; must be set before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from bevmtl.data.bev import BEVEncoder  # noqa: E402
from bevmtl.data.labels import MotionLabelMap  # noqa: E402
from bevmtl.data.motion import compensate_window  # noqa: E402
from bevmtl.data.semantickitti import SemanticKITTISequence, load_window  # noqa: E402
from bevmtl.data.visibility import RangeImage  # noqa: E402
from bevmtl.timing import time_call  # noqa: E402


def _pin_one_core() -> str:
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu}"
    return "not pinned (no sched_setaffinity on this platform)"


def _row(name: str, stats: tuple[float, float], note: str = "") -> None:
    print(f"  {name:<44s} {stats[0]:8.2f} ms   p90 {stats[1]:8.2f} ms   {note}")


def bench_preprocessing(seq: SemanticKITTISequence, t: int, num_frames: int, repeat: int) -> None:
    """Print per-stage timings for the window of ``num_frames`` scans ending at position ``t``."""
    enc = BEVEncoder()
    window = load_window(seq, t, num_frames)
    sizes = [len(f.points) for f in window.frames]
    labelled = window.frames[0].semantic is not None
    print(f"window: {seq.path} t={t} T={num_frames} points={sizes} labels={labelled}")
    read = time_call(lambda: load_window(seq, t, num_frames), repeat)
    _row("read files (T scans + labels)", read)
    explicit = time_call(lambda: compensate_window(window), repeat)
    _row("compensate_window (explicit, T-1 scans)", explicit)
    frame = window.frames[0]
    _row("rasterise one scan (3 channels)", time_call(lambda: enc.encode(frame.points), repeat))
    if labelled:
        assert frame.semantic is not None
        cells = enc.encode(frame.points).cells
        sem = frame.semantic
        label_map = MotionLabelMap.default()

        def labels() -> None:
            enc.encode_labels(cells, label_map.motion(sem))

        _row("labels of frame t (map + cells)", time_call(labels, repeat))
    total = time_call(lambda: enc.encode_window(window), repeat)
    _row("WINDOW: compensate + rasterise + labels", total, "<- target <= 10 ms")
    # A data loader keeps its outputs (batches, prefetch): each window then lands in memory
    # the process has not touched before, and the first writes page-fault.
    kept: list[object] = []

    def keep() -> None:
        kept.append(enc.encode_window(window))
        if len(kept) > 32:
            kept.pop(0)

    _row("WINDOW, outputs kept alive (fresh memory)", time_call(keep, repeat))
    out = np.zeros((num_frames, enc.num_channels, *enc.grid.shape), dtype=np.float32)
    _row(
        "WINDOW into a reused buffer (out=)",
        time_call(lambda: enc.encode_window(window, out=out), repeat),
    )
    # the channels that compare scans (bevmtl.data.visibility)
    _row(
        "range image of one scan (free_space)",
        time_call(lambda: RangeImage.from_points(frame.points), repeat),
    )
    # free_space: a range image per past scan; vacated: one of scan t besides
    setups = ((("free_space",), num_frames - 1), (("free_space", "vacated"), num_frames))
    for extra, images in setups:
        encode = BEVEncoder(channels=(*enc.channels, *extra)).encode_window
        _row(
            f"WINDOW + {' + '.join(extra)}",
            time_call(partial(encode, window), repeat),
            f"{images} range images",
        )


def bench_generator(frames: int, repeat: int) -> None:
    """Print the synthetic generator's throughput (scans/s, writing files included)."""
    from bevmtl.data.synth import SynthConfig, generate_sequence

    cfg = SynthConfig(num_frames=frames)
    rates = []
    for k in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate_sequence(Path(tmp) / "00", cfg, seed=k)
            rates.append(frames / (time.perf_counter() - t0))
            n = len(np.fromfile(Path(tmp) / "00" / "velodyne" / "000000.bin", np.float32)) // 4
    print(
        f"  generator: {statistics.median(rates):.2f} scans/s (median of {repeat} sequences of "
        f"{frames} scans, {n} points in scan 0)   <- target >= 2 scans/s"
    )


@dataclasses.dataclass(frozen=True)
class SpeedArgs:
    """``bevmtl-bench model`` speed options: threads, repeats, calibration windows, which
    onnxruntime file to profile, and how many layers to list."""

    threads: int = 1
    repeat: int = 10
    calibration_windows: int = 8
    profile: str = "int8_cpu"
    top: int = 12
    onnx: bool = True


def bench_speed(
    model: Any, frame_shape: tuple[int, ...], macs: int, dataset: Any, opts: SpeedArgs
) -> None:
    """The speed table: every variant's latency, GMAC/s and ratio to a one-thread SGEMM in this
    process, then the per-layer profile of one onnxruntime file."""
    from bevmtl.export.quantize import calibration_windows
    from bevmtl.export.speed import (
        format_layers,
        format_variants,
        layer_profile,
        sgemm_gmacs,
        variant_timings,
    )

    sgemm = sgemm_gmacs(threads=1)
    cal = list(calibration_windows(dataset, opts.calibration_windows)) if opts.onnx else []
    with tempfile.TemporaryDirectory(prefix="bevmtl-bench-") as tmp:
        rows = variant_timings(
            model, frame_shape, macs, sgemm, cal, opts.threads, opts.repeat, tmp, opts.onnx
        )
        print(f"speed ({opts.threads} thread(s), batch 1, {len(cal)} calibration windows):")
        print(format_variants(rows, macs, sgemm))
        path = Path(tmp) / f"model_{opts.profile}.onnx"
        if opts.onnx and opts.profile != "none":
            if not path.is_file():
                raise ValueError(f"--profile {opts.profile}: no such variant was exported")
            window = np.asarray(cal[0] if cal else np.zeros(frame_shape), np.float32)[None]
            print(f"per-layer profile, onnxruntime {opts.profile}:")
            print(format_layers(layer_profile(path, window, opts.threads), opts.top, sgemm))


def bench_gpu(overrides: list[str], device: str, repeat: int, engines: bool) -> None:
    """CUDA latency of the configured model (``conf/train.yaml`` + overrides): PyTorch FP32 and
    FP16, and TensorRT FP32/FP16 engines where TensorRT is installed."""
    import torch
    from hydra import compose, initialize_config_module

    from bevmtl.config import build
    from bevmtl.export.speed import device_timings
    from bevmtl.models.profile import count_macs

    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose("train", overrides=["paths.output_dir=.", *overrides])
    grid = build(cfg.data.grid)
    t, c = int(cfg.data.num_frames), len(cfg.data.channels)
    model = build(cfg.model).eval()
    macs = count_macs(model, ({"bev": torch.rand(1, t, c, *grid.shape)},))
    name = torch.cuda.get_device_name(0) if torch.cuda.is_available() else device
    print(
        f"model: {[n for n, _ in model.named_tasks()]} at {grid.shape[0]}x{grid.shape[1]} "
        f"cells, T={t}, C={c}, {macs / 1e9:.2f} GMAC; device {name}; torch {torch.__version__}"
    )
    print("| variant | median ms | p90 ms | GMAC/s | note |")
    print("|---|---|---|---|---|")
    for r in device_timings(model, (t, c, *grid.shape), macs, device, repeat, engines=engines):
        print(f"| {r.name} | {r.median_ms:.2f} | {r.p90_ms:.2f} | {r.gmacs:.0f} | {r.note} |")


def bench_model(
    overrides: list[str],
    repeat: int,
    train_steps: int,
    loader_batches: int,
    speed: SpeedArgs | None = None,
) -> None:
    """Print model size, MACs (whole model, backbone and each task), latency, the speed table
    (GMAC/s per variant against a one-thread SGEMM, per-layer profile) and training/data-loader
    throughput."""
    import torch
    from hydra import compose, initialize_config_module

    from bevmtl.config import build
    from bevmtl.models.profile import count_macs, count_parameters, fp32_size_mb, latency_ms

    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose("train", overrides=["paths.output_dir=.", *overrides])
    grid = build(cfg.data.grid)
    t, c = int(cfg.data.num_frames), len(cfg.data.channels)
    model = build(cfg.model).eval()
    tasks = dict(model.named_tasks())
    batch = {"bev": torch.rand(1, t, c, *grid.shape)}
    print(f"model: {[*tasks]} at {grid.shape[0]}x{grid.shape[1]} cells, T={t}, C={c}")
    print(f"  parameters {count_parameters(model):,}   FP32 {fp32_size_mb(model):.2f} MB")
    macs = count_macs(model, (batch,))
    features = None
    if model.backbone is not None:
        backbone_macs = count_macs(model.backbone, (batch["bev"][:, 0],))
        print(
            f"  backbone: {count_parameters(model.backbone):,} parameters, "
            f"{backbone_macs / 1e9:.3f} GMAC"
        )
        with torch.no_grad():
            features = model.backbone(batch["bev"][:, 0])
    for name, task in tasks.items():
        task_macs = count_macs(task, (features, batch))
        print(f"  task {name}: {count_parameters(task):,} parameters, {task_macs / 1e9:.3f} GMAC")
    print(f"  {macs / 1e9:.2f} GMAC per inference (T={t} frames, every task)")
    for threads in (1, 2):
        for cl in (False, True):
            med, p90 = latency_ms(model, (batch,), threads=threads, repeat=repeat, channels_last=cl)
            layout = "channels-last" if cl else "NCHW"
            print(f"  latency batch 1, {threads} thread(s), {layout:13s}: {med:7.1f} ms", end="")
            print(f" (p90 {p90:.1f})")
    # The data: the tasks' requests first, so that the batches carry every task's labels.
    dm = build(cfg.data)
    dm.request(model.data_requests())
    dm.prepare_data()
    dm.setup("fit")
    if speed is not None:
        bench_speed(model, (t, c, *grid.shape), macs, dm.dataset("train"), speed)
    if train_steps <= 0:
        return
    # Training throughput on one real batch, every task's loss (the loader is measured below).
    train_batch = next(iter(dm.train_dataloader()))
    targets = {name: task.build_targets(train_batch) for name, task in tasks.items()}
    if all(v is None for v in targets.values()):
        raise ValueError("bevmtl-bench model: the training batch carries no task's labels")
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    bs = int(train_batch["bev"].shape[0])
    torch.set_num_threads(2)
    t0 = time.perf_counter()
    for k in range(train_steps + 1):
        if k == 1:
            t0 = time.perf_counter()
        out = model(train_batch)
        terms = [
            term
            for name, task in tasks.items()
            if targets[name] is not None
            for term in task.loss(out[name], targets[name]).values()
        ]
        loss = torch.stack(terms).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    dt = time.perf_counter() - t0
    print(f"  training (2 threads, batch {bs}): {train_steps * bs / max(dt, 1e-9):.2f} samples/s")
    for workers in (0, 2):
        dm.num_workers = workers
        loader = dm.train_dataloader()
        it = iter(loader)
        next(it)
        t0 = time.perf_counter()
        n = 0
        for _ in range(loader_batches):
            try:
                n += len(next(it)["meta"])
            except StopIteration:
                break
        rate = n / (time.perf_counter() - t0)
        print(f"  data loader ({workers} workers, cache={dm.cache}): {rate:.1f} samples/s")


def bench_export(
    overrides: list[str],
    out: Path | None,
    threads: int,
    repeat: int,
    eval_windows: int | None,
    stream_sequence: Path | None,
    stream_scans: int,
) -> None:
    """Export a checkpoint and print the Table-3-style comparison (and streaming rates)."""
    from hydra import compose, initialize_config_module

    from bevmtl.cli.export import run_export

    with tempfile.TemporaryDirectory(prefix="bevmtl-bench-export-") as tmp:
        folder = out or Path(tmp)
        extra = [
            f"paths.output_dir={folder}",
            f"options.threads={threads}",
            f"options.latency_repeat={repeat}",
        ]
        if eval_windows is not None:
            extra.append(f"options.eval_windows={eval_windows}")
        with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
            cfg = compose("export", overrides=[*extra, *overrides])
        print(f"bevmtl-bench export: {os.cpu_count()} CPUs visible, {threads} thread(s)")
        result = run_export(cfg)
        if stream_sequence is None:
            return
        bench_streaming(folder, result.manifest["variants"], stream_sequence, stream_scans, threads)


def bench_streaming(folder: Path, variants: Any, sequence: Path, scans: int, threads: int) -> None:
    """End-to-end streaming rate of each exported variant: read the scan, preprocess the
    window, run the network, decode, write the prediction files; with ``threads == 1`` pinned
    to one core (the figure is then a one-core figure)."""
    from bevmtl.data.semantickitti import read_scan
    from bevmtl.infer import StreamingPredictor

    seq = SemanticKITTISequence(sequence)
    n = min(len(seq), scans)
    pin = _pin_one_core() if threads == 1 else f"{threads} threads, not pinned"
    print(
        f"streaming {n} scans of {seq.path} ({pin}): read + preprocess + network + decode + write"
    )
    stages = ("read", "preprocess", "model", "decode", "write")
    print("  variant   scans/s  ms/scan  " + "  ".join(f"{k:>10s}" for k in stages))
    with tempfile.TemporaryDirectory(prefix="bevmtl-bench-stream-") as out:
        for precision in variants:
            seg = StreamingPredictor.from_export(folder, precision=precision, threads=threads)
            totals, parts = [], []
            for i in range(n):
                t0 = time.perf_counter()
                points = read_scan(seq.scan_path(i))
                t1 = time.perf_counter()
                res = seg.step(points, seq.poses[i])
                t2 = time.perf_counter()
                seg.write(res, {"sequence": "bench", "frame": i}, Path(out))
                t3 = time.perf_counter()
                totals.append(t3 - t0)
                parts.append(
                    [(t1 - t0) * 1e3, *(res.timings_ms[k] for k in stages[1:4]), (t3 - t2) * 1e3]
                )
            steady = slice(1, None) if n > 1 else slice(None)
            med = statistics.median(totals[steady])
            cols = np.median(np.asarray(parts[steady]), axis=0)
            print(
                f"  {precision:<9s} {1 / med:7.1f}  {1e3 * med:7.1f}  "
                + "  ".join(f"{v:10.1f}" for v in cols)
            )


def _single_task_models(
    model_cfg: Any, batch: dict[str, Any], alone: Any
) -> dict[str, tuple[Any, str]]:
    """Per task of ``model_cfg``, the model with that task alone and a note on its backbone.

    ``model_cfg`` is resolved (interpolations into the backbone's config already filled in).
    A task alone runs without the backbone where its config builds and runs without one (its
    own encoders), else with it. ``alone`` (``bench.alone``, resolved, or None) is merged into
    each single-task model's config first: its ``tasks.<name>`` entries into the model of that
    task only, its other keys into every one.
    """
    import copy

    import torch
    from omegaconf import OmegaConf, open_dict

    from bevmtl.config import build

    models: dict[str, tuple[Any, str]] = {}
    for name in model_cfg.tasks:
        only = copy.deepcopy(model_cfg)
        with open_dict(only):
            only.tasks = {name: model_cfg.tasks[name]}
        if alone:
            extra = OmegaConf.to_container(alone)
            assert isinstance(extra, dict)
            mine = (extra.get("tasks") or {}).get(name)
            extra = {k: v for k, v in extra.items() if k != "tasks"}
            if mine:
                extra["tasks"] = {name: mine}
            only = OmegaConf.merge(only, extra)
        note = "no backbone"
        if only.get("backbone") is not None:
            bare = copy.deepcopy(only)
            with open_dict(bare):
                bare.backbone = None
            try:
                torch.manual_seed(0)
                model = build(bare).eval()
                with torch.inference_mode():
                    model(batch)
                models[name] = (model, "without the backbone")
                continue
            except Exception as err:  # the task needs the backbone (its features or widths)
                cause = err.__cause__ or err
                why = " ".join(str(cause).split())[:160]
                note = f"with the backbone (without it: {type(cause).__name__}: {why})"
        torch.manual_seed(0)
        models[name] = (build(only).eval(), note)
    return models


def bench_multitask(overrides: list[str], repeat: int, threads: int) -> None:
    """Inference cost of the multi-task model against each of its tasks run separately.

    Everything comes from one composed ``experiment=multitask`` (plus ``overrides``, e.g.
    ``task=[detection,motion,bev_semseg]`` with a plugin task on Hydra's search path): the
    multi-task model, and for each task a model with that task alone. A task alone drops the
    backbone where it builds and runs without one (e.g. a motion head with its own current-frame
    encoder), else keeps it (e.g. detection on the backbone's features). The config key
    ``bench.alone`` (optional) is merged into the single-task models' model config: what a task
    takes from the backbone in the multi-task model but must be given alone, e.g.
    ``+bench.alone.tasks.motion.head.encoder_widths=[16,32,64]`` for a motion head whose
    encoder widths are null (the backbone's). Prints parameters, GMAC and batch-1 CPU latency
    of each model, and the multi-task model's cost as a fraction of the single-task models'
    summed.
    """
    import torch
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from bevmtl.config import build
    from bevmtl.models.profile import count_macs, count_parameters

    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose("train", overrides=["paths.output_dir=.", "experiment=multitask", *overrides])
    # resolved while the backbone is still there: interpolations into it keep their values
    model_cfg = OmegaConf.create(OmegaConf.to_container(cfg.model, resolve=True))
    grid = build(cfg.data.grid)
    t, c = int(cfg.data.num_frames), len(cfg.data.channels)
    batch = {"bev": torch.rand(1, t, c, *grid.shape)}
    alone = cfg.get("bench", {}).get("alone") if "bench" in cfg else None
    if alone is not None:
        alone = OmegaConf.create(OmegaConf.to_container(alone, resolve=True))
    singles = _single_task_models(model_cfg, batch, alone)
    torch.manual_seed(0)
    models = {f"{name} alone": model for name, (model, _) in singles.items()}
    models["multi-task"] = build(model_cfg).eval()
    # Round-robin, one call of each model per round: timed one after the other, the later
    # models ran up to 30 % slower (allocator state), which would bias the comparison.
    samples: dict[str, list[float]] = {name: [] for name in models}
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.inference_mode():
            for model in models.values():
                for _ in range(3):
                    model(batch)
            for _ in range(repeat):
                for name, model in models.items():
                    t0 = time.perf_counter()
                    model(batch)
                    samples[name].append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(old_threads)
    rows = {}
    for name, model in models.items():
        ordered = sorted(samples[name])
        p90 = ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))]
        macs = count_macs(model, (batch,))
        rows[name] = (count_parameters(model), macs, statistics.median(ordered), p90)
    width = max(16, *(len(name) for name in rows))
    print(f"multi-task inference cost at {grid.shape[0]}x{grid.shape[1]} cells, T={t}, batch 1,")
    print(f"{threads} thread(s), median of {repeat}:")
    print(f"  {'model':{width}s} {'parameters':>11s} {'GMAC':>7s} {'latency ms':>11s} {'p90':>7s}")
    for name, (params, macs, med, p90) in rows.items():
        print(f"  {name:{width}s} {params:11,d} {macs / 1e9:7.3f} {med:11.1f} {p90:7.1f}")
    for name, (_, note) in singles.items():
        print(f"  {name} alone: {note}")
    multi = rows["multi-task"]
    alone_rows = [rows[f"{name} alone"] for name in singles]
    macs_sum = sum(r[1] for r in alone_rows)
    lat_sum = sum(r[2] for r in alone_rows)
    print(
        f"  multi-task / sum of single-task ({' + '.join(singles)}): "
        f"{multi[1] / max(macs_sum, 1):.2f} of the GMAC, "
        f"{multi[2] / max(lat_sum, 1e-9):.2f} of the latency"
    )


@cli_errors("bevmtl-bench")
def main(argv: list[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    if args_in[:1] == ["realism"]:  # its own parser and error prefix (bevmtl.cli.realism)
        from bevmtl.cli.realism import main as realism_main

        return realism_main(args_in[1:])
    ap = argparse.ArgumentParser(prog="bevmtl-bench", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what")
    sub.add_parser("realism", help="synthetic vs real scans (bevmtl-bench realism --help)")
    data = sub.add_parser("data", help="preprocessing and generator (default)")
    data.add_argument("--sequence", type=Path, help="SemanticKITTI sequence (default: synthetic)")
    data.add_argument("--poses-file", default="poses.txt")
    data.add_argument("--frame", type=int, default=None, help="window end position (default: T-1)")
    data.add_argument("--num-frames", type=int, default=3, help="window length T")
    data.add_argument("--repeat", type=int, default=30)
    data.add_argument("--generator-frames", type=int, default=5)
    data.add_argument("--generator-repeat", type=int, default=2)
    data.add_argument("--skip-generator", action="store_true")
    model = sub.add_parser("model", help="model size, MACs, latency, speed, throughput")
    model.add_argument("--repeat", type=int, default=10)
    model.add_argument("--train-steps", type=int, default=3, help="0: skip training figures")
    model.add_argument("--loader-batches", type=int, default=5)
    model.add_argument("--threads", type=int, default=1, help="threads of the speed table")
    model.add_argument("--calibration-windows", type=int, default=8, help="INT8 calibration")
    model.add_argument(
        "--profile", default="int8_cpu", choices=("fp32", "int8", "int8_cpu", "none")
    )
    model.add_argument("--top", type=int, default=12, help="layers per profile table")
    model.add_argument("--no-speed", action="store_true", help="skip the speed table")
    model.add_argument("--no-onnx", action="store_true", help="speed table: PyTorch only")
    model.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. experiment=quickstart")
    multi = sub.add_parser("multitask", help="multi-task model vs each task run separately")
    multi.add_argument("--repeat", type=int, default=20)
    multi.add_argument("--threads", type=int, default=1)
    multi.add_argument("overrides", nargs="*", help="Hydra overrides of experiment=multitask")
    gpu = sub.add_parser("gpu", help="CUDA FP32/FP16 latency, TensorRT engines where present")
    gpu.add_argument("--device", default="cuda")
    gpu.add_argument("--repeat", type=int, default=50)
    gpu.add_argument("--no-engines", action="store_true", help="skip the TensorRT engines")
    gpu.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. experiment=multitask")
    exp = sub.add_parser("export", help="Table 3: every exported variant's metrics, latency, size")
    exp.add_argument("--threads", type=int, default=2, help="CPU threads per inference")
    exp.add_argument("--repeat", type=int, default=30, help="timed calls per variant")
    exp.add_argument("--eval-windows", type=int, default=None, help="validation windows scored")
    exp.add_argument("--out", type=Path, default=None, help="keep the export in this folder")
    exp.add_argument("--stream-sequence", type=Path, default=None, help="sequence to stream")
    exp.add_argument("--stream-scans", type=int, default=30)
    exp.add_argument("overrides", nargs="*", help="Hydra overrides of conf/export.yaml")
    args = ap.parse_args(argv if argv is not None else None)
    if args.what == "export":
        bench_export(
            args.overrides,
            args.out,
            args.threads,
            args.repeat,
            args.eval_windows,
            args.stream_sequence,
            args.stream_scans,
        )
        return 0
    if args.what == "gpu":
        bench_gpu(args.overrides, args.device, args.repeat, not args.no_engines)
        return 0
    if args.what == "multitask":
        bench_multitask(args.overrides, args.repeat, args.threads)
        return 0
    if args.what == "model":
        speed = SpeedArgs(
            args.threads,
            args.repeat,
            args.calibration_windows,
            args.profile,
            args.top,
            not args.no_onnx,
        )
        bench_model(
            args.overrides,
            args.repeat,
            args.train_steps,
            args.loader_batches,
            None if args.no_speed else speed,
        )
        return 0
    if args.what is None:
        args = ap.parse_args(["data", *(argv or [])])
    print(f"bevmtl-bench: {_pin_one_core()}, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}")
    t = args.num_frames - 1 if args.frame is None else args.frame
    print("preprocessing:")
    if args.sequence is not None:
        seq = SemanticKITTISequence(args.sequence, poses_file=args.poses_file)
        bench_preprocessing(seq, t, args.num_frames, args.repeat)
    else:
        from bevmtl.data.synth import SynthConfig, generate_sequence

        with tempfile.TemporaryDirectory() as tmp:
            cfg = SynthConfig(num_frames=max(t + 1, args.num_frames))
            generate_sequence(Path(tmp) / "00", cfg, seed=0)
            bench_preprocessing(
                SemanticKITTISequence(Path(tmp) / "00"), t, args.num_frames, args.repeat
            )
    if not args.skip_generator:
        print("synthetic generator:")
        bench_generator(args.generator_frames, args.generator_repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
