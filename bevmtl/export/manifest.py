"""``manifest.json``: everything a deployment needs to feed the exported graph and read its outputs.

It records the BEV grid (LiDAR frame, x forward, y left, z up, metres), the channels and how each
is normalised, T and the frame order, the graph's input and output names and shapes (each output
with its task and key), per task what ``Task.export_info()`` gives (classes, decode rule, the
ids written back) and its outputs, opset and IR version, the library versions of the export, the
checkpoint's sha256, and per variant its file, size and sha256 (plus the parity, quantization and
evaluation reports). ``bevmtl.infer`` rebuilds the preprocessing from it, so a Jetson needs only
the manifest and the files next to it.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.visibility import free_space_fingerprint
from bevmtl.errors import BEVMTLError
from bevmtl.export.graph import GraphIO, TensorSpec
from bevmtl.fileio import atomic_write_text
from bevmtl.geometry import BEVGrid

__all__ = [
    "MANIFEST_NAME",
    "MANIFEST_VERSION",
    "ManifestError",
    "channel_normalisation",
    "check_complete",
    "encoder_from_manifest",
    "io_from_manifest",
    "library_versions",
    "read_manifest",
    "sha256_file",
    "verified_file",
    "write_manifest",
]

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
_REQUIRED = ("format_version", "grid", "channels", "num_frames", "inputs", "outputs", "variants")


class ManifestError(BEVMTLError):
    """A manifest that is missing, unreadable or inconsistent with its files."""


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def library_versions(extra: Sequence[str] = ()) -> dict[str, str | None]:
    """Versions of the packages an export depends on (``None`` where not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("bevmtl", "torch", "numpy", "onnx", "onnxruntime", "tensorrt", *extra):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def channel_normalisation(encoder: BEVEncoder) -> list[dict[str, Any]]:
    """Per BEV channel (in input order): name, formula and parameters, all mapping to [0, 1].

    Empty cells are 0 in every channel.
    """
    z0, z1 = encoder.grid.z_range
    height = {
        "formula": "(z - z_min) / (z_max - z_min) over the cell's points",
        "z_min": z0,
        "z_max": z1,
    }
    table: dict[str, dict[str, Any]] = {
        "max_height": {**height, "reduce": "max"},
        "mean_height": {**height, "reduce": "mean"},
        "min_height": {**height, "reduce": "min"},
        "max_intensity": {"formula": "clip(remission, 0, 1)", "reduce": "max"},
        "mean_intensity": {"formula": "clip(remission, 0, 1)", "reduce": "mean"},
        "log_density": {
            "formula": "min(1, ln(n + 1) / ln(density_norm)), n = points in the cell",
            "density_norm": encoder.density_norm,
        },
        "occupancy": {"formula": "1 where the cell has a point"},
        "free_space": {
            "formula": "share of frame t's points in the cell that lie where this frame's scan "
            "saw through (its nearest return about their direction, 3 x 3 bins, is further than "
            "margin + margin_per_metre * range beyond them); frame t's slot: seen through by any "
            "past frame",
            **free_space_fingerprint(),
        },
        "vacated": {
            "formula": "share of this frame's points (compensated into frame t) in the cell that "
            "lie where scan t sees through (the same test, the scans swapped); frame t's slot: "
            "the largest share of the past frames",
            **free_space_fingerprint(),
        },
    }
    return [{"name": c, **table[c], "range": [0.0, 1.0], "empty": 0.0} for c in encoder.channels]


def _spec_dict(spec: TensorSpec, frame: str | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {"name": spec.name, "shape": list(spec.shape), "dtype": spec.dtype}
    if frame is not None:
        d["frame"] = frame
    if spec.task is not None:
        d["task"], d["key"] = spec.task, spec.key
    return d


def build_manifest(
    *,
    io: GraphIO,
    encoder: BEVEncoder,
    num_frames: int,
    tasks: Mapping[str, Mapping[str, Any]] | None = None,
    classes: Mapping[str, Any] | None = None,
    opset: int,
    ir_version: int,
    exporter: str,
    checkpoint: str | list[str] | None,
    checkpoint_sha256: str | list[str] | None,
    target: Mapping[str, Any],
    variants: Mapping[str, Mapping[str, Any]],
    reports: Mapping[str, Any] | None = None,
    model_config: Mapping[str, Any] | None = None,
    complete: bool = True,
    test_time_augmentation: str = "none",
) -> dict[str, Any]:
    """The manifest as a plain dict (see the module docstring for what it holds).

    Args:
        io: inputs ``bev_t0..`` ``(1, C, H, W)`` and outputs of the FP32 graph.
        encoder: the rasteriser of training (grid, channels, label rule, density norm).
        num_frames: T.
        tasks: task name -> its record: ``{"outputs": {key: output name}, **export_info}``
            (``Task.export_info()``: classes, decode rule, ...); recorded under ``tasks``.
        classes: output name -> extra entries of that output's record (default none).
        opset / ir_version / exporter: of the ONNX files.
        checkpoint / checkpoint_sha256: where the weights came from (lists, in member order,
            for an ensemble).
        target: ``ExportTarget.to_dict()``.
        variants: precision -> ``{"file", "sha256", "size_mb", ...}``.
        reports: parity / quantization / evaluation reports.
        model_config: the model's config (``_target_`` tree), for the record.
        test_time_augmentation: the graph's own (``MultiTaskModel.set_test_time_augmentation``:
            ``mirror`` / ``shift`` / ``mirror_shift`` run each window's views inside the graph,
            so a runtime does nothing more; ``none``).
        complete: every check of the export passed and its files are final (``bevmtl-export``
            writes the manifest last, only then); readers refuse ``false`` (``check_complete``).
    """
    frames = ["t"] + [f"t-{k}" for k in range(1, num_frames)]
    grid = encoder.grid
    return {
        "format_version": MANIFEST_VERSION,
        "producer": "bevmtl-export",
        "complete": complete,
        "frame_convention": "LiDAR frame: x forward, y left, z up, metres (KITTI velodyne)",
        "grid": {
            **grid.to_dict(),
            "rows": "x (row = floor((x - x_min) / resolution))",
            "cols": "y (col = floor((y - y_min) / resolution))",
            "cell_index": "row * W + col; points outside the grid (or the z window) get -1",
        },
        "channels": channel_normalisation(encoder),
        "label_rule": encoder.label_rule,
        "num_frames": num_frames,
        "frame_order": frames,
        "compensation": "past scans mapped into frame t: p_t = inv(T_t) . T_k . p_k "
        "(LiDAR poses T = Tr^-1 . P . Tr)",
        "padding": "at a sequence start, missing past scans repeat the earliest scan",
        "inputs": [_spec_dict(s, f) for s, f in zip(io.inputs, frames, strict=True)],
        "outputs": [{**_spec_dict(s), **dict((classes or {}).get(s.name, {}))} for s in io.outputs],
        "tasks": {name: dict(record) for name, record in (tasks or {}).items()},
        "test_time_augmentation": test_time_augmentation,
        "opset": opset,
        "ir_version": ir_version,
        "exporter": exporter,
        "checkpoint": checkpoint,
        "checkpoint_sha256": checkpoint_sha256,
        "target": dict(target),
        "libraries": library_versions(),
        "variants": {k: dict(v) for k, v in variants.items()},
        "reports": dict(reports or {}),
        "model": dict(model_config or {}),
    }


def write_manifest(directory: str | os.PathLike[str], manifest: Mapping[str, Any]) -> Path:
    """Write ``<directory>/manifest.json`` atomically; returns its path."""
    path = Path(directory) / MANIFEST_NAME
    atomic_write_text(path, json.dumps(manifest, indent=2, default=_plain) + "\n")
    return path


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, tuple | set):
        return list(value)
    return str(value)


def read_manifest(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a manifest (the file, or the export folder holding ``manifest.json``).

    Raises:
        ManifestError: a missing or unreadable file (not UTF-8 JSON), missing keys, or another
            format version.
    """
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_NAME
    if not p.is_file():
        raise ManifestError(f"{p}: no manifest (expected the {MANIFEST_NAME} of a bevmtl export)")
    try:
        manifest = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, RecursionError, json.JSONDecodeError) as err:
        # RecursionError: JSON nested deeper than the interpreter's recursion limit
        reason = " ".join(str(err).split()) or type(err).__name__
        raise ManifestError(f"{p}: not a readable JSON manifest ({reason})") from err
    missing = (
        [k for k in _REQUIRED if k not in manifest] if isinstance(manifest, dict) else _REQUIRED
    )
    if missing:
        raise ManifestError(f"{p}: not a bevmtl export manifest (missing {list(missing)})")
    version = manifest["format_version"]
    if isinstance(version, bool) or version != MANIFEST_VERSION:
        raise ManifestError(
            f"{p}: format_version {str(version)[:40]}, this bevmtl reads {MANIFEST_VERSION}"
        )
    manifest["_path"] = str(p)
    check_complete(manifest)
    return dict(manifest)


def _where(manifest: Mapping[str, Any]) -> str:
    return str(manifest.get("_path", "manifest"))


def encoder_from_manifest(manifest: Mapping[str, Any]) -> BEVEncoder:
    """The training rasteriser (grid, channels, label rule, density norm) a manifest describes.

    Raises ``ManifestError`` naming the manifest for a malformed ``grid``, ``channels`` or
    ``label_rule`` entry.
    """
    try:
        g = manifest["grid"]
        grid = BEVGrid(
            x_range=tuple(g["x_range"]),
            y_range=tuple(g["y_range"]),
            z_range=tuple(g["z_range"]),
            resolution=g["resolution"],
        )
        chans = [c["name"] for c in manifest["channels"]]
        norms = [c["density_norm"] for c in manifest["channels"] if "density_norm" in c]
        kwargs: dict[str, Any] = {"density_norm": float(norms[0])} if norms else {}
        return BEVEncoder(grid=grid, channels=chans, label_rule=manifest["label_rule"], **kwargs)
    except BEVMTLError as err:
        raise ManifestError(f"{_where(manifest)}: {err}") from err
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ManifestError(
            f"{_where(manifest)}: malformed grid/channels/label_rule ({type(err).__name__}: "
            f"{' '.join(str(err).split())[:200]})"
        ) from err


def io_from_manifest(manifest: Mapping[str, Any]) -> GraphIO:
    """The graph inputs and outputs a manifest records; ``ManifestError`` for malformed ones."""

    def spec(d: Mapping[str, Any]) -> TensorSpec:
        return TensorSpec(d["name"], tuple(d["shape"]), d["dtype"], d.get("task"), d.get("key"))

    try:
        return GraphIO(
            tuple(spec(d) for d in manifest["inputs"]), tuple(spec(d) for d in manifest["outputs"])
        )
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ManifestError(
            f"{_where(manifest)}: malformed inputs/outputs ({type(err).__name__}: "
            f"{' '.join(str(err).split())[:200]})"
        ) from err


# ----------------------------------------------------------------------------- completeness


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _manifest_path(manifest: Mapping[str, Any]) -> str:
    return str(manifest.get("_path", MANIFEST_NAME))


def _failed_parity(manifest: Mapping[str, Any]) -> str | None:
    """The FP32 parity gate the manifest's own reports record as failed, if any."""
    reports = manifest.get("reports")
    if not isinstance(reports, Mapping):
        return None
    options, parity = reports.get("options"), reports.get("parity")
    if not (isinstance(options, Mapping) and isinstance(parity, Mapping)):
        return None
    atol, fp32 = options.get("parity_atol"), parity.get("onnxruntime_fp32")
    if not (_number(atol) and isinstance(fp32, Mapping) and _number(fp32.get("max_abs_diff"))):
        return None
    worst = fp32["max_abs_diff"]
    if not (fp32.get("windows", 1) and worst > atol):
        return None
    try:
        shown = f"{worst:.3g}"
    except OverflowError:  # an int beyond float range
        shown = str(worst)[:20]
    return f"FP32 max abs logit difference {shown} above parity_atol={str(atol)[:20]}"


def check_complete(manifest: Mapping[str, Any]) -> None:
    """Refuse a manifest that does not describe a finished export (``read_manifest`` calls it).

    ``bevmtl-export`` writes the manifest last, marked ``"complete": true``, once every check
    passed; a manifest marked otherwise, or one whose own reports record a failed FP32 parity
    gate (older versions wrote the manifest of such an export before raising), is refused.
    The files it lists are checked when one is opened (``verified_file``).

    Raises:
        ManifestError: one line naming the manifest.
    """
    where = _manifest_path(manifest)
    mark = manifest.get("complete", True)  # manifests from before the mark: see the reports
    if mark is not True:
        raise ManifestError(
            f"{where}: marked complete={str(mark)[:40]}: not a finished export (export again)"
        )
    failed = _failed_parity(manifest)
    if failed:
        raise ManifestError(
            f"{where}: records a failed parity check ({failed}): the export did not complete "
            "and its files must not be deployed (export again)"
        )


def verified_file(manifest: Mapping[str, Any], precision: str, artefact: str = "file") -> Path:
    """The path of one variant's file, checked against the manifest's record of it.

    Args:
        manifest: as ``read_manifest`` returns it (with ``_path``).
        precision: the variant (``fp32``, ``fp16``, ``int8``, ``int8_cpu``).
        artefact: ``"file"`` (its ONNX file; ``size_mb``, ``sha256``) or ``"engine"`` (its
            TensorRT plan; ``engine_size_mb``, ``engine_sha256``).

    Raises:
        ManifestError: no such variant or entry, a name that is not a plain file name in the
            export folder, a file that is not there, or one whose size or sha256 differs from
            what the manifest records (truncated, replaced, or from another export).
    """
    where = _manifest_path(manifest)
    variants = manifest.get("variants")
    variant = variants.get(precision) if isinstance(variants, Mapping) else None
    if not isinstance(variant, Mapping):
        raise ManifestError(f"{where}: no {precision!r} variant")
    name = variant.get(artefact)
    if not (
        isinstance(name, str)
        and name.isprintable()
        and name not in ("", ".", "..")
        and Path(name).name == name
    ):
        raise ManifestError(
            f"{where}: the {precision} variant's {artefact!r} entry {str(name)[:80]!r} is not "
            "the name of a file in the export folder"
        )
    path = Path(where).parent / name
    if not path.is_file():
        raise ManifestError(
            f"{path}: listed by {where} ({precision} variant) but not there: an incomplete "
            "export folder (export again, or copy every file the manifest lists)"
        )
    prefix = "" if artefact == "file" else f"{artefact}_"
    size, recorded = path.stat().st_size, variant.get(f"{prefix}size_mb")
    if _number(recorded) and size / 1e6 != recorded:
        raise ManifestError(
            f"{path}: {size} bytes, {where} records {recorded} MB for the {precision} variant "
            "(a truncated or replaced file: export again)"
        )
    digest = variant.get(f"{prefix}sha256")
    try:
        actual = sha256_file(path) if isinstance(digest, str) else None
    except OSError as err:
        raise ManifestError(f"{path}: not readable ({err.strerror or err})") from err
    if isinstance(digest, str) and actual != digest.lower():
        raise ManifestError(
            f"{path}: sha256 differs from the one {where} records for the {precision} variant "
            "(a changed or partly written file: export again)"
        )
    return path
