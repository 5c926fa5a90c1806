"""The export hook: from a trained model to everything a deployment target needs.

``export_checkpoint`` (``bevmtl-export``) and ``ExportCallback`` (end of fit) both call
``export_model``, which writes into one folder:

    model_fp32.onnx      the deployable graph (``bevmtl.export.graph``), opset 17, IR 8
    model_fp16.onnx      float16 weights and activations (strongly typed TensorRT)
    model_int8.onnx      INT8 QDQ, symmetric, calibrated on training windows (TensorRT)
    model_int8_cpu.onnx  INT8 QDQ with uint8 activations (onnxruntime CPU; ``cpu`` target)
    model_<p>.plan       TensorRT engines, only where TensorRT and a CUDA GPU are present
    build_engine.sh      trtexec commands for the Jetson target
    evaluation.md/.json  every variant on the validation split: IoU, latency, size (Table 3)
    manifest.json        grid, channels, I/O, classes, versions, hashes, reports

Each file is written under a temporary name and renamed, so a reader never sees a partial one.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevmtl.data.labels import RAW_MOVING, RAW_STATIC
from bevmtl.export.evaluate import VariantResult, evaluate_variants, format_table, measure_latency
from bevmtl.export.graph import DeployableGraph, GraphIO
from bevmtl.export.manifest import build_manifest, sha256_file, write_manifest
from bevmtl.export.onnx import ExportError, convert_fp16, export_onnx
from bevmtl.export.quantize import CalibrationError, calibration_windows, quantize_int8
from bevmtl.export.runtime import Backend, OrtBackend, TorchBackend
from bevmtl.export.target import ExportTarget, build_script
from bevmtl.fileio import atomic_path, atomic_write_text
from bevmtl.models.multitask import MultiTaskModel

__all__ = ["ExportOptions", "ExportResult", "export_checkpoint", "export_model"]

log = logging.getLogger("bevmtl.export")


@dataclass(frozen=True)
class ExportOptions:
    """How to export (``options`` in ``conf/export.yaml``).

    Args:
        opset / ir_version / exporter: of the ONNX files (see ``bevmtl.export.onnx``).
        parity_split / parity_windows / parity_atol: windows for the PyTorch-vs-onnxruntime
            check of the FP32 file; the export fails when the max abs logit difference exceeds
            ``parity_atol`` (``None``: report only).
        calibration_split / calibration_windows: INT8 calibration windows (the training split
            by default), evenly spaced over the split.
        calibrate_method: ``minmax``, ``entropy`` or ``percentile``.
        keep_float: convolutions left in float in INT8 (``first``, ``output``).
        per_channel: per-output-channel INT8 weight scales.
        evaluate: score every variant on ``eval_split`` (``eval_windows`` of them; ``None``:
            all) and time it (``latency_repeat`` calls, ``threads`` CPU threads).
        build_engines: build TensorRT engines where TensorRT and a CUDA GPU are present.
    """

    opset: int = 17
    ir_version: int | None = 8
    exporter: str = "torchscript"
    parity_split: str | None = None
    parity_windows: int = 8
    parity_atol: float | None = 1e-4
    calibration_split: str | None = None
    calibration_windows: int = 64
    calibrate_method: str = "minmax"
    keep_float: Sequence[str] = ("first", "output")
    per_channel: bool = True
    evaluate: bool = True
    eval_split: str | None = None
    eval_windows: int | None = None
    latency_repeat: int = 20
    threads: int = 2
    build_engines: bool = True

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


@dataclass
class ExportResult:
    """What an export wrote.

    Attributes:
        out_dir: the export folder.
        manifest: the manifest as written.
        files: variant or artefact name -> path.
        table: the Table-3-style markdown (empty without evaluation).
        rows: the evaluated rows.
    """

    out_dir: Path
    manifest: dict[str, Any]
    files: dict[str, Path] = field(default_factory=dict)
    table: str = ""
    rows: list[VariantResult] = field(default_factory=list)


def _classes(io: GraphIO) -> dict[str, Any]:
    """Class names and the raw ids written back, per output with a class axis of 2."""
    out: dict[str, Any] = {}
    for spec in io.outputs:
        if spec.task == "motion" and spec.key == "logits" and spec.shape[1] == 2:
            out[spec.name] = {
                "classes": ["static", "moving"],
                "raw_ids": {"static": RAW_STATIC, "moving": RAW_MOVING},
            }
    return out


def _windows(dataset: Any, limit: int) -> list[np.ndarray]:
    return list(calibration_windows(dataset, limit))


def _size_mb(path: Path) -> float:
    return path.stat().st_size / 1e6


def _parity(
    reference: Backend, other: Backend, windows: Sequence[np.ndarray]
) -> dict[str, float | int]:
    """Max abs difference per output and moving-mask agreement of ``other`` against
    ``reference`` over ``windows (T, C, H, W)``."""
    worst: dict[str, float] = {}
    agree = cells = 0
    for w in windows:
        a, b = reference.run(w), other.run(w)
        for name in a:
            worst[name] = max(worst.get(name, 0.0), float(np.abs(a[name] - b[name]).max()))
            if a[name].ndim == 4 and a[name].shape[1] == 2:
                agree += int((a[name].argmax(1) == b[name].argmax(1)).sum())
                cells += a[name][:, 0].size
    report: dict[str, float | int] = {f"max_abs_diff_{k}": v for k, v in worst.items()}
    report["max_abs_diff"] = max(worst.values()) if worst else 0.0
    report["mask_agreement"] = agree / cells if cells else 1.0
    report["windows"] = len(windows)
    return report


def _dataset(datamodule: Any, split: str | None, default: str, what: str) -> Any:
    name = split or default
    if name not in datamodule.splits:
        error = CalibrationError if what == "calibration_split" else ExportError
        raise error(
            f"options.{what}={name!r} is not one of data.splits {sorted(datamodule.splits)}"
        )
    datamodule.prepare_data()
    return datamodule.dataset(name)


def export_model(
    model: MultiTaskModel,
    datamodule: Any,
    out_dir: str | os.PathLike[str],
    target: ExportTarget | None = None,
    options: ExportOptions | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    model_config: Mapping[str, Any] | None = None,
) -> ExportResult:
    """Export ``model`` for ``target`` into ``out_dir`` (see the module docstring).

    Args:
        model: the trained multi-task model (moved to the CPU, in eval mode).
        datamodule: the ``BEVDataModule`` of training: its grid, channels and T fix the graph's
            shapes; its splits give the parity, calibration and evaluation windows.
        out_dir: the export folder (created).
        target: the deployment target (default: ``ExportTarget()``, the CPU).
        options: export settings.
        checkpoint: the checkpoint file the weights came from (hashed into the manifest).
        model_config: the model's config, recorded in the manifest.

    Raises:
        ExportError: a failed ONNX check or parity above ``options.parity_atol``.
        CalibrationError: INT8 asked for without calibration windows.
    """
    target = target or ExportTarget()
    opts = options or ExportOptions()
    if not isinstance(model, MultiTaskModel):
        raise ExportError(f"expected a bevmtl MultiTaskModel, got {type(model).__name__}")
    model = model.cpu().eval()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    encoder = datamodule.encoder
    frame_shape = (int(datamodule.num_frames), encoder.num_channels, *encoder.grid.shape)
    graph = DeployableGraph(model, frame_shape)
    files: dict[str, Path] = {}
    variants: dict[str, dict[str, Any]] = {}
    reports: dict[str, Any] = {"options": opts.to_dict()}

    def record(precision: str, path: Path, **extra: Any) -> None:
        files[precision] = path
        variants[precision] = {
            "file": path.name,
            "sha256": sha256_file(path),
            "size_mb": _size_mb(path),
            **extra,
        }

    # Calibration windows are checked before anything is written.
    cal_set = None
    if any(p in target.precisions for p in ("int8", "int8_cpu")):
        cal_set = _dataset(
            datamodule, opts.calibration_split, datamodule.train_split, "calibration_split"
        )
        if opts.calibration_windows < 1 or len(cal_set) == 0:
            raise CalibrationError(
                f"options.calibration_windows={opts.calibration_windows}, split "
                f"{opts.calibration_split or datamodule.train_split!r} of data.root="
                f"{datamodule.root} has {len(cal_set)} windows: INT8 needs training windows "
                "to calibrate on"
            )

    # FP32 ONNX + parity against PyTorch on onnxruntime CPU.
    fp32 = out / "model_fp32.onnx"
    io = export_onnx(graph, fp32, opts.opset, opts.ir_version, opts.exporter)
    record("fp32", fp32, weights="float32", activations="float32")
    torch_fp32 = TorchBackend(graph, threads=opts.threads)
    ort = {"fp32": OrtBackend(fp32, io, threads=opts.threads, precision="fp32")}
    parity_set = _windows(
        _dataset(datamodule, opts.parity_split, datamodule.val_split, "parity_split"),
        opts.parity_windows,
    )
    parity = {"onnxruntime_fp32": _parity(torch_fp32, ort["fp32"], parity_set)}
    reports["parity"] = parity
    log.info("FP32 ONNX parity (onnxruntime CPU vs PyTorch): %s", parity["onnxruntime_fp32"])

    if "fp16" in target.precisions:
        fp16 = out / "model_fp16.onnx"
        convert_fp16(fp32, fp16)
        record("fp16", fp16, weights="float16", activations="float16 (float32 I/O)")
        ort["fp16"] = OrtBackend(fp16, io, threads=opts.threads, precision="fp16")
        parity["onnxruntime_fp16"] = _parity(torch_fp32, ort["fp16"], parity_set)

    int8_kinds = [p for p in ("int8", "int8_cpu") if p in target.precisions]
    if int8_kinds and cal_set is not None:
        reports["quantization"] = {}
        for kind in int8_kinds:
            path = out / f"model_{kind}.onnx"
            q = quantize_int8(
                fp32,
                path,
                calibration_windows(cal_set, opts.calibration_windows),
                io,
                keep_float=opts.keep_float,
                per_channel=opts.per_channel,
                method=opts.calibrate_method,
                symmetric_activations=kind == "int8",
                source=f"split {opts.calibration_split or datamodule.train_split!r} of "
                f"{datamodule.root}",
            )
            reports["quantization"][kind] = q.to_dict()
            record(kind, path, **{"quantization": q.to_dict()})
            ort[kind] = OrtBackend(path, io, threads=opts.threads, precision=kind)
            parity[f"onnxruntime_{kind}"] = _parity(torch_fp32, ort[kind], parity_set)

    checksum = sha256_file(checkpoint) if checkpoint is not None else None
    header = [
        f"checkpoint sha256 {checksum}" if checksum else "checkpoint: in-memory model",
        "inputs " + ", ".join(f"{s.name} {tuple(s.shape)}" for s in io.inputs),
    ]
    trt_backends: dict[str, Backend] = {}
    if target.engine:
        script = out / "build_engine.sh"
        onnx_files: dict[str, str] = {
            p: files[p].name for p in ("fp32", "fp16", "int8") if p in files
        }
        with atomic_path(script) as tmp:
            tmp.write_text(build_script(target, onnx_files, header))
            tmp.chmod(0o755)
        files["build_engine.sh"] = script
        trt_backends = _engines(target, opts, files, variants, io, torch_fp32, parity_set, parity)

    def finish() -> dict[str, Any]:
        return _write(
            out,
            io,
            encoder,
            opts,
            checksum,
            checkpoint,
            target,
            variants,
            reports,
            model_config,
            files,
        )

    if parity_set and opts.parity_atol is not None:
        worst = float(parity["onnxruntime_fp32"]["max_abs_diff"])
        if worst > opts.parity_atol:
            finish()  # the manifest records the failed parity check
            raise ExportError(
                f"{fp32}: onnxruntime differs from PyTorch by {worst:.3g} (max abs logit) on "
                f"{len(parity_set)} windows, above options.parity_atol={opts.parity_atol}"
            )

    table, rows = "", list[VariantResult]()
    if opts.evaluate:
        table, rows = _evaluate(datamodule, opts, graph, torch_fp32, ort, trt_backends, variants)
        reports["evaluation"] = [r.to_dict() for r in rows]
        atomic_write_text(out / "evaluation.md", table + "\n")
        atomic_write_text(
            out / "evaluation.json", json.dumps([r.to_dict() for r in rows], indent=2) + "\n"
        )
        files["evaluation.md"] = out / "evaluation.md"
    return ExportResult(out, finish(), files, table, rows)


def _write(
    out: Path,
    io: GraphIO,
    encoder: Any,
    opts: ExportOptions,
    checksum: str | None,
    checkpoint: Any,
    target: ExportTarget,
    variants: dict[str, dict[str, Any]],
    reports: dict[str, Any],
    model_config: Mapping[str, Any] | None,
    files: dict[str, Path],
) -> dict[str, Any]:
    import onnx

    ir = onnx.load(str(files["fp32"]), load_external_data=False).ir_version
    manifest = build_manifest(
        io=io,
        encoder=encoder,
        num_frames=len(io.inputs),
        classes=_classes(io),
        opset=opts.opset,
        ir_version=int(ir),
        exporter=opts.exporter,
        checkpoint=str(checkpoint) if checkpoint is not None else None,
        checkpoint_sha256=checksum,
        target=target.to_dict(),
        variants=variants,
        reports=reports,
        model_config=model_config,
    )
    files["manifest"] = write_manifest(out, manifest)
    return manifest


def _engines(
    target: ExportTarget,
    opts: ExportOptions,
    files: dict[str, Path],
    variants: dict[str, dict[str, Any]],
    io: GraphIO,
    reference: Backend,
    windows: Sequence[np.ndarray],
    parity: dict[str, Any],
) -> dict[str, Backend]:
    """Build and check the engines where TensorRT runs here; otherwise only say why not."""
    from bevmtl.export.tensorrt import TensorRTBackend, build_engine, tensorrt_status

    ok, why = tensorrt_status()
    if not (ok and opts.build_engines):
        log.info("TensorRT engines not built here (%s): run build_engine.sh on the device", why)
        return {}
    import tensorrt as trt

    typed = target.strongly_typed or int(trt.__version__.split(".")[0]) >= 11
    out: dict[str, Backend] = {}
    for p in target.engine_precisions:
        if p not in files:
            continue
        source = files["int8"] if p == "int8" else files[p] if typed else files["fp32"]
        plan = files["fp32"].parent / f"model_{p}.plan"
        build_engine(source, plan, p, target.workspace_mb, strongly_typed=typed)
        variants[p]["engine"] = plan.name
        variants[p]["engine_sha256"] = sha256_file(plan)
        variants[p]["engine_size_mb"] = _size_mb(plan)
        variants[p]["engine_built_with"] = why
        files[f"{p}.plan"] = plan
        out[p] = TensorRTBackend(plan, io, precision=p)
        parity[f"tensorrt_{p}"] = _parity(reference, out[p], windows)
    return out


def _evaluate(
    datamodule: Any,
    opts: ExportOptions,
    graph: DeployableGraph,
    torch_fp32: TorchBackend,
    ort: Mapping[str, Backend],
    trt: dict[str, Backend],
    variants: dict[str, dict[str, Any]],
) -> tuple[str, list[VariantResult]]:
    from bevmtl.models.profile import fp32_size_mb

    dataset = _dataset(datamodule, opts.eval_split, datamodule.val_split, "eval_split")
    backends: dict[str, Backend] = {"FP32 PyTorch (CPU)": torch_fp32}
    sizes = {"FP32 PyTorch (CPU)": fp32_size_mb(graph.model)}
    labels = {"fp32": "FP32", "fp16": "FP16", "int8": "INT8 (TensorRT QDQ)", "int8_cpu": "INT8-CPU"}
    for p, b in ort.items():
        name = f"{labels[p]} onnxruntime (CPU)"
        backends[name] = b
        sizes[name] = variants[p]["size_mb"]
    for p, b in trt.items():
        name = f"{labels[p]} TensorRT"
        backends[name] = b
        sizes[name] = variants[p]["engine_size_mb"]
    if torch.cuda.is_available():
        import copy

        for half in (False, True):
            name = f"{'FP16' if half else 'FP32'} PyTorch (CUDA)"
            backends[name] = TorchBackend(copy.deepcopy(graph), device="cuda", half=half)
            sizes[name] = sizes["FP32 PyTorch (CPU)"] / (2 if half else 1)
    scores = evaluate_variants(backends, dataset, limit=opts.eval_windows)
    frames = dataset[0]["bev"].numpy()
    latency = measure_latency(backends, frames, repeat=opts.latency_repeat)
    rows = [
        VariantResult(
            name,
            b.name,
            b.precision,
            sizes[name],
            scores[name],
            latency[name],
            int(scores[name]["windows"]),
        )
        for name, b in backends.items()
    ]
    title = (
        f"Exported variants on split {opts.eval_split or datamodule.val_split!r} "
        f"({rows[0].windows} windows), batch 1, {opts.threads} CPU thread(s) for CPU rows"
    )
    return format_table(rows, title), rows


def export_checkpoint(
    ckpt_path: str | os.PathLike[str],
    datamodule: Any,
    out_dir: str | os.PathLike[str],
    target: ExportTarget | None = None,
    options: ExportOptions | None = None,
    trusted_targets: Sequence[str] = (),
) -> ExportResult:
    """Export a bevmtl checkpoint (``bevmtl-export``): the model is rebuilt from the config
    stored in it and checked against ``datamodule``'s grid, channels and T first.

    Raises:
        CheckpointError: not a bevmtl checkpoint, weights that do not fit its model, a model
            that is not a ``MultiTaskModel``, or data that does not match.
    """
    from bevmtl.checkpoint import check_data, load_model, require_model_type

    where = f"ckpt_path={ckpt_path}"
    model, cfg = load_model(Path(ckpt_path), trusted=trusted_targets)
    require_model_type(model, MultiTaskModel, where)
    check_data(cfg, datamodule, where)
    assert isinstance(model, MultiTaskModel)
    return export_model(model, datamodule, out_dir, target, options, ckpt_path, cfg.get("model"))
