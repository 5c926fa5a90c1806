"""``manifest.json``: everything a deployment needs to feed the exported graph and read its outputs.

It records the BEV grid (LiDAR frame, x forward, y left, z up, metres), the channels and how each
is normalised, T and the frame order, the graph's input and output names and shapes, the classes
and the raw ids written back, opset and IR version, the library versions of the export, the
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
from bevmtl.errors import BEVMTLError
from bevmtl.export.graph import GraphIO, TensorSpec
from bevmtl.fileio import atomic_write_text
from bevmtl.geometry import BEVGrid

__all__ = [
    "MANIFEST_NAME",
    "MANIFEST_VERSION",
    "ManifestError",
    "channel_normalisation",
    "encoder_from_manifest",
    "io_from_manifest",
    "library_versions",
    "read_manifest",
    "sha256_file",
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
    classes: Mapping[str, Any],
    opset: int,
    ir_version: int,
    exporter: str,
    checkpoint: str | None,
    checkpoint_sha256: str | None,
    target: Mapping[str, Any],
    variants: Mapping[str, Mapping[str, Any]],
    reports: Mapping[str, Any] | None = None,
    model_config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The manifest as a plain dict (see the module docstring for what it holds).

    Args:
        io: inputs ``bev_t0..`` ``(1, C, H, W)`` and outputs of the FP32 graph.
        encoder: the rasteriser of training (grid, channels, label rule, density norm).
        num_frames: T.
        classes: output name -> ``{"names": [...], "raw_ids": {...}}``.
        opset / ir_version / exporter: of the ONNX files.
        checkpoint / checkpoint_sha256: where the weights came from.
        target: ``ExportTarget.to_dict()``.
        variants: precision -> ``{"file", "sha256", "size_mb", ...}``.
        reports: parity / quantization / evaluation reports.
        model_config: the model's config (``_target_`` tree), for the record.
    """
    frames = ["t"] + [f"t-{k}" for k in range(1, num_frames)]
    grid = encoder.grid
    return {
        "format_version": MANIFEST_VERSION,
        "producer": "bevmtl-export",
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
        "outputs": [{**_spec_dict(s), **dict(classes.get(s.name, {}))} for s in io.outputs],
        "decode": "moving = argmax over the class axis == 1 (moving); a point takes its cell's "
        "prediction, points outside the grid are static",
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
        ManifestError: a missing or unreadable file, or missing keys.
    """
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_NAME
    if not p.is_file():
        raise ManifestError(f"{p}: no manifest (expected the {MANIFEST_NAME} of a bevmtl export)")
    try:
        manifest = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ManifestError(f"{p}: not a readable JSON manifest ({err})") from err
    missing = (
        [k for k in _REQUIRED if k not in manifest] if isinstance(manifest, dict) else _REQUIRED
    )
    if missing:
        raise ManifestError(f"{p}: not a bevmtl export manifest (missing {list(missing)})")
    if manifest["format_version"] != MANIFEST_VERSION:
        raise ManifestError(
            f"{p}: format_version {manifest['format_version']}, this bevmtl reads "
            f"{MANIFEST_VERSION}"
        )
    manifest["_path"] = str(p)
    return dict(manifest)


def encoder_from_manifest(manifest: Mapping[str, Any]) -> BEVEncoder:
    """The training rasteriser (grid, channels, label rule, density norm) a manifest describes."""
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


def io_from_manifest(manifest: Mapping[str, Any]) -> GraphIO:
    """The graph inputs and outputs a manifest records."""

    def spec(d: Mapping[str, Any]) -> TensorSpec:
        return TensorSpec(d["name"], tuple(d["shape"]), d["dtype"], d.get("task"), d.get("key"))

    return GraphIO(
        tuple(spec(d) for d in manifest["inputs"]), tuple(spec(d) for d in manifest["outputs"])
    )
