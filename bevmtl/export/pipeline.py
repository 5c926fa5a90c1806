"""The export hook: from a trained model to everything a deployment target needs.

``export_checkpoint`` (``bevmtl-export``) and ``ExportCallback`` (end of fit) both call
``export_model``, which writes into one folder:

    model_fp32.onnx      the deployable graph (``bevmtl.export.graph``), opset 17, IR 8
    model_fp16.onnx      float16 weights and activations (strongly typed TensorRT)
    model_int8.onnx      INT8 QDQ, symmetric, calibrated on training windows (TensorRT)
    model_int8_cpu.onnx  INT8 QDQ with uint8 activations (onnxruntime CPU; ``cpu`` target)
    model_<p>.plan       TensorRT engines, only where TensorRT and a CUDA GPU are present
    build_engine.sh      trtexec commands for the Jetson target
    evaluation.md/.json  every variant on the validation split: each task's metrics, latency,
                         size (Table 3)
    manifest.json        grid, channels, I/O, per-task info (classes, decode), versions,
                         hashes, reports

The whole export is built in a temporary folder and moved into place only when every check
passed (the FP32 parity gate above all), ``manifest.json`` last: a failed or interrupted export
leaves the folder as it was (absent, or the previous complete export), and a folder without a
manifest is no export to ``bevmtl.export.runtime.open_backend``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from bevmtl.export.evaluate import (
    AGREEMENT,
    VariantResult,
    decode_agreement,
    evaluate_variants,
    format_table,
    group_outputs,
    max_abs_diff,
    measure_latency,
)
from bevmtl.export.graph import DeployableGraph, GraphIO
from bevmtl.export.manifest import MANIFEST_NAME, build_manifest, sha256_file, write_manifest
from bevmtl.export.onnx import ExportError, convert_fp16, export_onnx
from bevmtl.export.quantize import (
    CALIBRATION_METHODS,
    TENSORRT_OP_TYPES,
    CalibrationError,
    calibration_windows,
    quantize_int8,
)
from bevmtl.export.runtime import Backend, OrtBackend, TorchBackend
from bevmtl.export.target import ExportTarget, build_script
from bevmtl.fileio import atomic_dir, atomic_path, atomic_write_text
from bevmtl.models.multitask import MultiTaskModel

if TYPE_CHECKING:
    from bevmtl.checkpoint import CheckpointPaths

__all__ = ["ExportOptions", "ExportResult", "export_checkpoint", "export_model"]

log = logging.getLogger("bevmtl.export")


@dataclass(frozen=True)
class ExportOptions:
    """How to export (``options`` in ``conf/export.yaml``).

    Args:
        opset / ir_version / exporter: of the ONNX files (see ``bevmtl.export.onnx``).
        parity_split / parity_windows / parity_atol: windows for the PyTorch-vs-onnxruntime
            check of the FP32 file: every graph output (each task's raw maps) is compared, and
            the export fails when the largest max abs difference exceeds ``parity_atol``
            (``None``: report only).
        calibration_split / calibration_windows: INT8 calibration windows (the training split
            by default), evenly spaced over the split.
        calibrate_method: ``minmax``, ``entropy`` or ``percentile`` for both INT8 files;
            ``None`` (default): each file's own, ``percentile`` for the TensorRT file (``int8``,
            which quantizes ``TENSORRT_OP_TYPES`` only) and ``minmax`` for ``int8_cpu`` (see
            ``bevmtl.export.quantize``).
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
    calibrate_method: str | None = None
    keep_float: Sequence[str] = ("first", "output")
    per_channel: bool = True
    evaluate: bool = True
    eval_split: str | None = None
    eval_windows: int | None = None
    latency_repeat: int = 20
    threads: int = 2
    build_engines: bool = True

    def __post_init__(self) -> None:
        if self.calibrate_method is not None and self.calibrate_method not in CALIBRATION_METHODS:
            raise ExportError(
                f"options.calibrate_method={self.calibrate_method!r}: choose from "
                f"{list(CALIBRATION_METHODS)} or null (each INT8 file's own)"
            )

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


def _task_records(model: MultiTaskModel, io: GraphIO) -> dict[str, dict[str, Any]]:
    """Per task, what the manifest records: its graph outputs (key -> output name), its
    ``Task.export_info()`` (classes, decode rule, ...) and its ``decode_options()`` in effect
    (the operating point ``StreamingPredictor.from_export`` applies)."""
    records: dict[str, dict[str, Any]] = {}
    for name, task in model.named_tasks():
        outputs = {s.key: s.name for s in io.outputs if s.task == name}
        records[name] = {
            "outputs": outputs,
            **task.export_info(),
            "decode_options": task.decode_options(),
        }
    return records


def _windows(dataset: Any, limit: int) -> list[np.ndarray]:
    return list(calibration_windows(dataset, limit))


def _size_mb(path: Path) -> float:
    return path.stat().st_size / 1e6


def _parity(
    reference: Backend,
    other: Backend,
    windows: Sequence[np.ndarray],
    io: GraphIO,
    model: MultiTaskModel,
) -> dict[str, Any]:
    """``other`` against ``reference`` over ``windows (T, C, H, W)``, on every graph output.

    Returns:
        ``max_abs_diff_<output>`` per output (``inf`` for a NaN or a missing output),
        ``max_abs_diff`` the worst of them and ``worst_output`` its name, ``agreement_<task>``
        per task (fraction of equal boolean/integer ``Task.decode`` elements, where its decode
        has any), ``windows``.
    """
    tasks = dict(model.named_tasks())
    worst = {name: 0.0 for name in io.output_names}
    equal = dict.fromkeys(tasks, 0)
    total = dict.fromkeys(tasks, 0)
    with torch.no_grad():
        for w in windows:
            a, b = reference.run(w), other.run(w)
            for name in io.output_names:
                d = max_abs_diff(a[name], b[name]) if name in b else float("inf")
                worst[name] = max(worst[name], d)
            if any(name not in b for name in io.output_names):
                continue
            ga, gb = group_outputs(a, io), group_outputs(b, io)
            for t, task in tasks.items():
                e, n = decode_agreement(task.decode(gb[t]), task.decode(ga[t]))
                equal[t] += e
                total[t] += n
    report: dict[str, Any] = {f"max_abs_diff_{k}": v for k, v in worst.items()}
    top = max(worst, key=lambda k: worst[k]) if worst else None
    report["max_abs_diff"] = worst[top] if top is not None else 0.0
    report["worst_output"] = top
    for t in tasks:
        if total[t]:
            report[f"{AGREEMENT}_{t}"] = equal[t] / total[t]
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
    checkpoint: CheckpointPaths | None = None,
    model_config: Mapping[str, Any] | None = None,
) -> ExportResult:
    """Export ``model`` for ``target`` into ``out_dir`` (see the module docstring).

    The stages (FP32 graph and its parity gate, the other ONNX variants, the engines, the
    evaluation, the manifest) build the export in a temporary folder; it becomes ``out_dir``
    only when every one passed, so a failed export leaves ``out_dir`` as it was: absent, or
    the previous complete export (see ``_staging``).

    Args:
        model: the trained multi-task model (moved to the CPU, in eval mode).
        datamodule: the ``BEVDataModule`` of training: its grid, channels and T fix the graph's
            shapes; its splits give the parity, calibration and evaluation windows.
        out_dir: the export folder (created, or updated in place: files that are not export
            artefacts, such as Hydra's ``.hydra/`` or a ``source.ckpt``, are left alone).
        target: the deployment target (default: ``ExportTarget()``, the CPU).
        options: export settings.
        checkpoint: the checkpoint file the weights came from (hashed into the manifest), or
            the files of an ensemble's members (each hashed; the manifest lists them in order).
        model_config: the model's config, recorded in the manifest.

    Raises:
        ExportError: a failed ONNX check, parity above ``options.parity_atol``, or an
            ``out_dir`` that is not a folder.
        CalibrationError: INT8 asked for without calibration windows.
    """
    target = target or ExportTarget()
    opts = options or ExportOptions()
    if not isinstance(model, MultiTaskModel):
        raise ExportError(f"expected a bevmtl MultiTaskModel, got {type(model).__name__}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"out_dir={out}: exists and is not a folder")
    model = model.cpu().eval()
    # the samples carry what the tasks score on (boxes of their classes, extra fields)
    datamodule.request(model.data_requests())
    encoder = datamodule.encoder
    frame_shape = (int(datamodule.num_frames), encoder.num_channels, *encoder.grid.shape)
    graph = DeployableGraph(model, frame_shape)
    # The calibration and parity windows are checked before anything is written.
    cal_set = _calibration_set(datamodule, target, opts)
    parity_set = _windows(
        _dataset(datamodule, opts.parity_split, datamodule.val_split, "parity_split"),
        opts.parity_windows,
    )
    checksum: str | list[str] | None = None
    source: str | list[str] | None = None
    if checkpoint is not None:
        from bevmtl.checkpoint import checkpoint_paths

        paths = checkpoint_paths(checkpoint)
        sums = [sha256_file(p) for p in paths]
        source, checksum = (paths[0], sums[0]) if len(paths) == 1 else (paths, sums)
    with _staging(out) as folder:
        work = _Work(folder, opts, {"options": opts.to_dict()}, model)
        io = _onnx_fp32(work, graph)
        torch_fp32 = TorchBackend(graph, threads=opts.threads)
        _parity_gate(work, io, torch_fp32, parity_set, out)
        _onnx_variants(work, io, target, datamodule, cal_set, torch_fp32, parity_set)
        trt = _engine_stage(work, io, target, torch_fp32, parity_set, checksum)
        table, rows = _evaluation_stage(work, datamodule, graph, torch_fp32, trt)
        manifest = _write(work, io, encoder, checksum, source, target, model_config)
    files = {name: out / path.name for name, path in work.files.items()}
    return ExportResult(out, manifest, files, table, rows)


@dataclass
class _Work:
    """An export being built: its (temporary) folder and what the stages put in it so far.

    Attributes:
        folder: where the files are written.
        opts: the export settings.
        reports: ``options``, ``parity``, ``quantization``, ``evaluation`` (for the manifest).
        model: the model exported (its tasks decode the parity windows).
        files: variant or artefact name -> path in ``folder``.
        variants: precision -> the manifest's record of its file.
        ort: precision -> its ONNX file on onnxruntime (CPU).
    """

    folder: Path
    opts: ExportOptions
    reports: dict[str, Any]
    model: MultiTaskModel
    files: dict[str, Path] = field(default_factory=dict)
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)
    ort: dict[str, Backend] = field(default_factory=dict)

    @property
    def parity(self) -> dict[str, Any]:
        """Backend name -> parity report against PyTorch FP32 (``_parity``)."""
        parity: dict[str, Any] = self.reports.setdefault("parity", {})
        return parity

    def record(self, precision: str, path: Path, **extra: Any) -> None:
        """Add the file of variant ``precision`` (hashed and sized for the manifest)."""
        self.files[precision] = path
        self.variants[precision] = {
            "file": path.name,
            "sha256": sha256_file(path),
            "size_mb": _size_mb(path),
            **extra,
        }


#: Names of the files an export writes (``_install`` replaces or removes these, nothing else).
_ARTEFACT = re.compile(r"model_\w+\.(onnx|plan)|build_engine\.sh|evaluation\.(md|json)")


@contextlib.contextmanager
def _staging(out: Path) -> Iterator[Path]:
    """A temporary folder to build the export in; it becomes the export in ``out`` when the
    block ends without an error, and is removed otherwise (``out`` is then untouched).

    A new ``out`` appears whole, by one rename (``atomic_dir``). An existing ``out`` (the Hydra
    run folder ``bevmtl-export`` writes into by default, the ``ExportCallback``'s folder holding
    ``source.ckpt``, a previous export, a mount point) is not swapped as a whole, which would
    drop the files that are not the export's: the export is built in a hidden folder inside
    it and moved in by ``_install``.
    """
    if not out.exists():
        with atomic_dir(out) as folder:
            yield folder
        return
    folder = Path(tempfile.mkdtemp(prefix=".export.", suffix=".tmp", dir=out))
    try:
        yield folder
        _install(folder, out)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _install(folder: Path, out: Path) -> None:
    """Move the export built in ``folder`` into the existing folder ``out``, manifest last.

    The previous manifest is removed first, so that until the new one is in place the folder
    reads as no export (``ManifestError``), never as a mix of two; the previous export's files
    that the new one does not have are removed; everything else in ``out`` stays.
    """
    names = {p.name for p in folder.iterdir()}
    (out / MANIFEST_NAME).unlink(missing_ok=True)
    for name in sorted(names - {MANIFEST_NAME}):
        os.replace(folder / name, out / name)
    for old in out.iterdir():
        if old.name not in names and _ARTEFACT.fullmatch(old.name) and old.is_file():
            old.unlink()
    os.replace(folder / MANIFEST_NAME, out / MANIFEST_NAME)


def _calibration_set(datamodule: Any, target: ExportTarget, opts: ExportOptions) -> Any:
    """The INT8 calibration split where the target asks for INT8 (else ``None``), checked."""
    if not any(p in target.precisions for p in ("int8", "int8_cpu")):
        return None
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
    return cal_set


def _onnx_fp32(work: _Work, graph: DeployableGraph) -> GraphIO:
    """Stage 1, the graph: ``model_fp32.onnx``; returns its inputs and outputs."""
    opts = work.opts
    fp32 = work.folder / "model_fp32.onnx"
    io = export_onnx(graph, fp32, opts.opset, opts.ir_version, opts.exporter)
    work.record("fp32", fp32, weights="float32", activations="float32")
    return io


def _parity_gate(
    work: _Work,
    io: GraphIO,
    torch_fp32: TorchBackend,
    windows: Sequence[np.ndarray],
    out: Path,
) -> None:
    """Stage 2: the FP32 file on onnxruntime CPU against PyTorch; above
    ``options.parity_atol`` the export stops here, before anything reaches ``out``."""
    opts = work.opts
    work.ort["fp32"] = OrtBackend(work.files["fp32"], io, threads=opts.threads, precision="fp32")
    report = _parity(torch_fp32, work.ort["fp32"], windows, io, work.model)
    work.parity["onnxruntime_fp32"] = report
    log.info("FP32 ONNX parity (onnxruntime CPU vs PyTorch): %s", report)
    if windows and opts.parity_atol is not None:
        worst = float(report["max_abs_diff"])
        if worst > opts.parity_atol:
            raise ExportError(
                f"out_dir={out}: model_fp32.onnx on onnxruntime differs from PyTorch by "
                f"{worst:.3g} (max abs difference, output {report['worst_output']}) on "
                f"{len(windows)} windows, above options.parity_atol={opts.parity_atol}; the "
                "export was not written"
            )


def _onnx_variants(
    work: _Work,
    io: GraphIO,
    target: ExportTarget,
    datamodule: Any,
    cal_set: Any,
    torch_fp32: TorchBackend,
    windows: Sequence[np.ndarray],
) -> None:
    """Stage 3: the FP16 and INT8 QDQ files the target asks for, each checked for parity
    (reported, not gated)."""
    opts, folder = work.opts, work.folder
    if "fp16" in target.precisions:
        fp16 = folder / "model_fp16.onnx"
        convert_fp16(work.files["fp32"], fp16)
        work.record("fp16", fp16, weights="float16", activations="float16 (float32 I/O)")
        work.ort["fp16"] = OrtBackend(fp16, io, threads=opts.threads, precision="fp16")
        work.parity["onnxruntime_fp16"] = _parity(
            torch_fp32, work.ort["fp16"], windows, io, work.model
        )

    int8_kinds = [p for p in ("int8", "int8_cpu") if p in target.precisions]
    if not (int8_kinds and cal_set is not None):
        return
    work.reports["quantization"] = {}
    for kind in int8_kinds:
        path = folder / f"model_{kind}.onnx"
        q = quantize_int8(
            work.files["fp32"],
            path,
            calibration_windows(cal_set, opts.calibration_windows),
            io,
            keep_float=opts.keep_float,
            per_channel=opts.per_channel,
            method=opts.calibrate_method or ("percentile" if kind == "int8" else "minmax"),
            symmetric_activations=kind == "int8",
            op_types=TENSORRT_OP_TYPES if kind == "int8" else None,
            source=f"split {opts.calibration_split or datamodule.train_split!r} of "
            f"{datamodule.root}",
        )
        work.reports["quantization"][kind] = q.to_dict()
        work.record(kind, path, **{"quantization": q.to_dict()})
        work.ort[kind] = OrtBackend(path, io, threads=opts.threads, precision=kind)
        work.parity[f"onnxruntime_{kind}"] = _parity(
            torch_fp32, work.ort[kind], windows, io, work.model
        )


def _checksum_text(checksum: str | list[str] | None) -> str:
    """The build script's line naming the weights: one checkpoint's sha256 or each member's."""
    if checksum is None:
        return "checkpoint: in-memory model"
    if isinstance(checksum, list):
        return "checkpoints (an ensemble) sha256 " + ", ".join(checksum)
    return f"checkpoint sha256 {checksum}"


def _engine_stage(
    work: _Work,
    io: GraphIO,
    target: ExportTarget,
    torch_fp32: TorchBackend,
    windows: Sequence[np.ndarray],
    checksum: str | list[str] | None,
) -> dict[str, Backend]:
    """Stage 4, for a target with engines: ``build_engine.sh``, and the engines themselves
    where TensorRT runs here; returns the TensorRT backends built."""
    if not target.engine:
        return {}
    header = [
        _checksum_text(checksum),
        "inputs " + ", ".join(f"{s.name} {tuple(s.shape)}" for s in io.inputs),
    ]
    script = work.folder / "build_engine.sh"
    onnx_files: dict[str, str] = {
        p: work.files[p].name for p in ("fp32", "fp16", "int8") if p in work.files
    }
    with atomic_path(script) as tmp:
        tmp.write_text(build_script(target, onnx_files, header))
        tmp.chmod(0o755)
    work.files["build_engine.sh"] = script
    return _engines(
        target,
        work.opts,
        work.files,
        work.variants,
        io,
        torch_fp32,
        windows,
        work.parity,
        work.model,
    )


def _evaluation_stage(
    work: _Work,
    datamodule: Any,
    graph: DeployableGraph,
    torch_fp32: TorchBackend,
    trt: dict[str, Backend],
) -> tuple[str, list[VariantResult]]:
    """Stage 5 (``options.evaluate``): every variant scored and timed on the evaluation split,
    written to ``evaluation.md``/``.json``; returns the table and its rows."""
    if not work.opts.evaluate:
        return "", []
    table, rows = _evaluate(datamodule, work.opts, graph, torch_fp32, work.ort, trt, work.variants)
    work.reports["evaluation"] = [r.to_dict() for r in rows]
    atomic_write_text(work.folder / "evaluation.md", table + "\n")
    atomic_write_text(
        work.folder / "evaluation.json",
        json.dumps([r.to_dict() for r in rows], indent=2) + "\n",
    )
    work.files["evaluation.md"] = work.folder / "evaluation.md"
    return table, rows


def _write(
    work: _Work,
    io: GraphIO,
    encoder: Any,
    checksum: str | list[str] | None,
    checkpoint: str | list[str] | None,
    target: ExportTarget,
    model_config: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """Stage 6, the manifest (written last: its presence marks a complete export)."""
    import onnx

    opts = work.opts
    ir = onnx.load(str(work.files["fp32"]), load_external_data=False).ir_version
    manifest = build_manifest(
        io=io,
        encoder=encoder,
        num_frames=len(io.inputs),
        tasks=_task_records(work.model, io),
        opset=opts.opset,
        ir_version=int(ir),
        exporter=opts.exporter,
        checkpoint=checkpoint,
        checkpoint_sha256=checksum,
        target=target.to_dict(),
        variants=work.variants,
        reports=work.reports,
        model_config=model_config,
        test_time_augmentation=work.model.test_time_augmentation,
    )
    work.files["manifest"] = write_manifest(work.folder, manifest)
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
    model: MultiTaskModel,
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
        parity[f"tensorrt_{p}"] = _parity(reference, out[p], windows, io, model)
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
    from bevmtl.data.datamodule import WindowCollate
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
    scores = evaluate_variants(
        backends,
        dataset,
        graph.model,
        limit=opts.eval_windows,
        collate=WindowCollate(datamodule.fields),
        io=graph.io,
    )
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
    ckpt_path: CheckpointPaths,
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
    from bevmtl.checkpoint import check_data, checkpoint_where, load_model

    model, cfg = load_model(ckpt_path, trusted=trusted_targets)
    check_data(cfg, datamodule, checkpoint_where(ckpt_path))
    return export_model(model, datamodule, out_dir, target, options, ckpt_path, cfg.get("model"))
