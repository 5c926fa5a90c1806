"""Streaming inference for any set of tasks: one raw scan (and its pose, if known) at a time.

``StreamingPredictor.step(points, pose)`` keeps the past T-1 scans, builds the window
``[t, t-1, ...]`` exactly as the data pipeline does (``Window`` + ``BEVEncoder.encode_window``:
past scans compensated into frame t, padded with the earliest scan at the start of a stream, the
same rasteriser and normalisation as training), runs the network on PyTorch, onnxruntime or
TensorRT, and hands every task its raw outputs: the task decodes them (``Task.decode``, the path
training and evaluation use) and back-projects per-point values (``Task.point_outputs``).

    pred = StreamingPredictor.from_export("outputs/export", precision="int8_cpu", threads=2)
    for points, pose in scans:          # (N, 4) x, y, z [m], remission; (4, 4) LiDAR pose
        result = pred.step(points, pose)
        result.points["motion"]["moving"]      # (N,) bool per input point
        result.decoded["motion"]["moving"]     # (H, W) bool, rows along x, columns along y
        result.decoded["detection"]["boxes"]   # (D, 7) where a detection task is exported

Without poses (a robot without SLAM): ``pred.step(points)`` estimates each scan's pose with
LiDAR odometry (``bevmtl.data.odometry.LidarOdometry``, KISS-ICP, ``pip install
"bevmtl[odometry]"``), built on the first pose-less step unless one is passed as ``odometry``;
``result.pose`` is the pose used. A stream takes poses on every step or on none: mixing the two
raises ``DataError`` (``reset()`` starts a new stream, and a new odometry map).

Non-finite input: points with a NaN or inf (x, y, z or remission) are left out of the window,
get the cell index -1 (outside the grid) for the per-point outputs and are counted in
``StreamResult.dropped``. A scan with no finite point at all (or no point) is a sensor or file
fault, not an empty scene: ``step`` raises ``DataError`` and leaves the stream as it was (the
next scan's window uses the history from before it).

The tasks come from the checkpoint or from the export's manifest (its stored model config,
rebuilt through the allow-list of ``bevmtl.checkpoint``; only their decoding runs). Importing
this module loads neither Lightning, Hydra nor torchmetrics.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt
import torch

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.semantickitti import DataError, Frame, Window
from bevmtl.export.runtime import Backend, TorchBackend, open_backend

if TYPE_CHECKING:
    from bevmtl.checkpoint import CheckpointPaths
    from bevmtl.data.odometry import LidarOdometry
    from bevmtl.models.multitask import MultiTaskModel

__all__ = ["StreamResult", "StreamingPredictor", "StreamingSegmenter"]


@dataclass(frozen=True)
class StreamResult:
    """What every task predicts for one scan.

    Attributes:
        decoded: task -> its ``decode`` output for this scan (numpy, batch dimension removed;
            e.g. motion ``moving (H, W) bool``, detection ``boxes (D, 7)``, ``scores (D,)``).
        points: task -> its per-point outputs ``{key: (N, ...)}`` for every input point
            (points outside the grid or non-finite take the task's value for cell -1).
        raw: graph output name -> raw map with the batch dimension removed (``(K, H, W)``).
        cells: ``(N,) int64`` flat cell index of each input point, ``-1`` outside the grid or
            non-finite.
        padded: ``(T,) bool`` which past frames repeat the earliest scan (stream start).
        timings_ms: ``preprocess``, ``model`` and ``decode`` wall times (and ``odometry``
            where the pose was estimated).
        dropped: input points with a NaN or inf that were left out.
        pose: ``(4, 4) float64`` LiDAR pose of the scan used for compensation (metres): the one
            given, or the odometry's estimate in the stream's first LiDAR frame.
    """

    decoded: dict[str, dict[str, np.ndarray]]
    points: dict[str, dict[str, np.ndarray]]
    raw: dict[str, np.ndarray]
    cells: npt.NDArray[np.int64]
    padded: tuple[bool, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)
    dropped: int = 0
    pose: npt.NDArray[np.float64] | None = None


def _output_groups(tasks: Sequence[str], names: Sequence[str]) -> dict[str, dict[str, str]]:
    """task -> {key: graph output name} for outputs named ``<task>_<key>`` (the longest task
    name that prefixes an output wins, so task names may contain underscores)."""
    groups: dict[str, dict[str, str]] = {t: {} for t in tasks}
    for name in names:
        owners = [t for t in tasks if name.startswith(f"{t}_")]
        if owners:
            task = max(owners, key=len)
            groups[task][name[len(task) + 1 :]] = name
    return groups


class StreamingPredictor:
    """Per-scan inference with a rolling buffer of the past ``T - 1`` scans.

    Args:
        backend: runs the graph on ``(T, C, H, W)`` windows (``bevmtl.export.runtime``).
        encoder: the training rasteriser (grid, channels, normalisation).
        num_frames: ``T``.
        model: the ``MultiTaskModel`` whose tasks decode the backend's outputs (its weights are
            not used with an ONNX/TensorRT backend).
        compensate: map past scans into frame t with the poses (as in training).
        odometry: the pose source of ``step`` calls without a pose: ``"auto"`` (default) builds
            a ``LidarOdometry()`` on the first such call, a ``LidarOdometry`` is used as given
            (reset with the stream), None makes the pose required.
    """

    def __init__(
        self,
        backend: Backend,
        encoder: BEVEncoder,
        num_frames: int,
        model: MultiTaskModel,
        compensate: bool = True,
        odometry: LidarOdometry | Literal["auto"] | None = "auto",
    ) -> None:
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        want = (num_frames, encoder.num_channels, *encoder.grid.shape)
        if backend.io.frame_shape != want:
            raise ValueError(
                f"backend takes windows {backend.io.frame_shape}, the encoder and T give {want}"
            )
        self.model = model
        self.tasks = dict(model.named_tasks())
        self.groups = _output_groups(list(self.tasks), backend.io.output_names)
        empty = [t for t, keys in self.groups.items() if not keys]
        if empty:
            raise ValueError(
                f"backend has no output of task(s) {empty} (outputs {backend.io.output_names})"
            )
        self.backend = backend
        self.encoder = encoder
        self.num_frames = num_frames
        self.compensate = compensate
        self._past: deque[tuple[Frame, npt.NDArray[np.float64]]] = deque(maxlen=num_frames - 1)
        self._buffer = np.zeros(want, dtype=np.float32)
        if isinstance(odometry, str) and odometry != "auto":
            raise ValueError(f"odometry must be 'auto', a LidarOdometry or None, got {odometry!r}")
        self.odometry = odometry
        #: ``"given"`` or ``"odometry"`` once the stream's first scan is in; None before.
        self._pose_source: str | None = None

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_export(
        cls,
        export_dir: str | os.PathLike[str],
        backend: str = "onnxruntime",
        precision: str = "fp32",
        threads: int | None = None,
        device: str = "cuda",
        trusted_targets: Sequence[str] = (),
    ) -> StreamingPredictor:
        """A predictor for an export folder: preprocessing from its ``manifest.json``, the tasks
        from its stored model config (allow-listed targets only, ``bevmtl.checkpoint``), the
        network from its ``precision`` variant on ``backend`` (``onnxruntime`` or
        ``tensorrt``)."""
        from bevmtl.checkpoint import build_model, require_model_type
        from bevmtl.export.manifest import ManifestError, encoder_from_manifest, read_manifest
        from bevmtl.models.multitask import MultiTaskModel

        manifest = read_manifest(export_dir)
        runner = open_backend(export_dir, backend, precision, threads=threads, device=device)
        where = f"{export_dir}/manifest.json"
        if not isinstance(manifest.get("model"), dict) or not manifest["model"]:
            raise ManifestError(f"{where}: no model config: re-export with this bevmtl")
        with torch.device("cpu"):
            model = build_model(manifest["model"], where, trusted_targets)
        require_model_type(model, MultiTaskModel, where)
        assert isinstance(model, MultiTaskModel)
        # the operating point exported (older manifests: the stored config's)
        records = manifest.get("tasks")
        if not isinstance(records, dict):
            records = {}
        options = {
            n: r["decode_options"]
            for n, r in records.items()
            if isinstance(r, dict) and isinstance(r.get("decode_options"), dict)
        }
        try:
            model.set_decode_options(options)
        except ValueError as err:
            raise ManifestError(f"{where}: tasks.*.decode_options: {err}") from None
        return cls(runner, encoder_from_manifest(manifest), int(manifest["num_frames"]), model)

    @classmethod
    def from_checkpoint(
        cls,
        ckpt_path: CheckpointPaths,
        device: str = "cpu",
        threads: int | None = None,
        half: bool = False,
        trusted_targets: Sequence[str] = (),
        tta: str = "none",
    ) -> StreamingPredictor:
        """A PyTorch predictor from a bevmtl checkpoint; grid, channels, label rule and T come
        from the config stored in it. Only allow-listed targets are built (``bevmtl.checkpoint``;
        ``trusted_targets`` adds the caller's); raises ``CheckpointError`` for a foreign,
        untrusted or broken file. Several paths run their models as one ensemble
        (``bevmtl.models.ensemble``; ``load_model`` checks that they agree). ``tta``: test-time
        augmentation (``MultiTaskModel.set_test_time_augmentation``: ``none``, ``mirror``,
        ``shift`` or ``mirror_shift``; ``ConfigError`` where the model cannot)."""
        from bevmtl.checkpoint import (
            apply_test_time_augmentation,
            checkpoint_where,
            grid_from_config,
            load_model,
        )

        where = checkpoint_where(ckpt_path)
        model, cfg = load_model(ckpt_path, trusted=trusted_targets)
        data = cfg.get("data", {})
        grid = grid_from_config(cfg, where)
        kwargs = {k: data[k] for k in ("channels", "label_rule") if k in data}
        encoder = BEVEncoder(grid=grid, **kwargs)
        apply_test_time_augmentation(model, tta, grid, "tta")
        t = int(data.get("num_frames", 3))
        shape = (t, encoder.num_channels, *grid.shape)
        runner = TorchBackend.from_model(model, shape, device=device, threads=threads, half=half)
        return cls(runner, encoder, t, model)

    # ------------------------------------------------------------------ streaming

    def reset(self) -> None:
        """Forget the past scans (a new sequence starts), and the odometry's map and poses."""
        self._past.clear()
        self._pose_source = None
        if self.odometry is not None and not isinstance(self.odometry, str):
            self.odometry.reset()

    def _check_pose_source(self, source: str) -> None:
        """``DataError`` where this step's pose source is not the stream's."""
        if self._pose_source is None or self._pose_source == source:
            return
        if source == "odometry":
            raise DataError(
                "step() without a pose in a stream whose scans came with poses: pass a pose to "
                "every step, or call reset() to start a new stream estimated by odometry"
            )
        raise DataError(
            "step() with a pose in a stream whose poses come from LiDAR odometry (the first "
            "scans had none): the two frames do not match; pass no pose, or call reset() first"
        )

    def _odometry_pose(self, points: Any) -> npt.NDArray[np.float64]:
        """``(4, 4) float64`` LiDAR pose of this scan ``(N, >=4)`` in the stream's first LiDAR
        frame [m], from the odometry (built here on first use). The points are checked first,
        so a scan that ``window`` rejects never reaches the odometry's map."""
        if self.odometry is None:
            raise DataError(
                "step() needs a (4, 4) LiDAR pose: this predictor was built with odometry=None "
                "(pass odometry='auto' or a LidarOdometry to estimate poses from the scans)"
            )
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise DataError(f"points must be (N, 4) x, y, z, remission; got {pts.shape}")
        finite = np.isfinite(pts[:, :4]).all(axis=1)
        if not finite.any():
            self.window(points, np.eye(4))  # raises its "no finite point" error
        if isinstance(self.odometry, str):  # "auto": the first pose-less step builds it
            from bevmtl.data.odometry import LidarOdometry

            self.odometry = LidarOdometry()
        return self.odometry.step(pts[finite, :3] if not finite.all() else pts[:, :3])

    @property
    def history(self) -> int:
        """How many past scans are buffered (at most ``T - 1``)."""
        return len(self._past)

    def window(self, points: Any, pose: Any) -> tuple[Window, npt.NDArray[np.bool_]]:
        """The window ending at this scan (past scans from the buffer, padded at the start),
        and ``(N,) bool`` which input points are finite. Does not advance the stream.

        Args:
            points: ``(N, >=4)`` x, y, z [m] (this scan's LiDAR frame), remission.
            pose: ``(4, 4)`` LiDAR pose of the scan in the world frame (metres).

        Raises:
            DataError: a wrong shape, a non-finite pose, or a scan without a finite point.
        """
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise DataError(f"points must be (N, 4) x, y, z, remission; got {pts.shape}")
        tf = np.asarray(pose, dtype=np.float64)
        if tf.shape != (4, 4) or not np.isfinite(tf).all():
            raise DataError(f"pose must be a finite (4, 4) LiDAR pose, got shape {tf.shape}")
        if np.isfinite(pts[:, :4]).all():  # one fast pass; the row mask only when needed
            finite = np.ones(len(pts), dtype=bool)
        else:
            finite = np.isfinite(pts[:, :4]).all(axis=1)
        if not finite.any():
            raise DataError(
                f"scan of {len(pts)} points has no finite point (x, y, z, remission all NaN/inf "
                "or no point at all): a sensor or file fault; the stream was not advanced"
                if len(pts)
                else "scan has no point: a sensor or file fault; the stream was not advanced"
            )
        kept = pts[:, :4] if finite.all() else pts[finite, :4]
        current = Frame(np.ascontiguousarray(kept, dtype=np.float32), None, None)
        past = list(reversed(self._past))  # newest first
        frames, poses = [current], [tf]
        padded = [False]
        for k in range(1, self.num_frames):
            if k <= len(past):
                frame, p = past[k - 1]
                frames.append(frame)
                poses.append(p)
                padded.append(False)
            else:  # repeat the earliest scan, as load_window does at a sequence start
                frame, p = past[-1] if past else (current, tf)
                frames.append(frame)
                poses.append(p)
                padded.append(True)
        ids = tuple(range(len(frames)))
        window = Window("stream", ids, tuple(frames), np.stack(poses), tuple(padded))
        return window, finite

    def step(self, points: Any, pose: Any = None) -> StreamResult:
        """Segment one scan.

        Args:
            points: ``(N, 4)`` x, y, z [m] in this scan's LiDAR frame, remission in [0, 1].
            pose: ``(4, 4)`` LiDAR pose of the scan in a fixed world frame (metres), e.g.
                ``SemanticKITTISequence.poses[i]``; None: estimated by the ``odometry`` (in the
                LiDAR frame of the stream's first scan).

        Raises:
            DataError: see ``window``; a stream mixing posed and pose-less steps; the stream
                history (and the odometry) is then unchanged.
            OdometryError: a pose-less step where kiss_icp is not installed.
        """
        source = "given" if pose is not None else "odometry"
        self._check_pose_source(source)
        t_odo = time.perf_counter()
        if pose is None:
            pose = self._odometry_pose(points)
        t0 = time.perf_counter()
        window, finite = self.window(points, pose)
        enc = self.encoder.encode_window(window, compensate=self.compensate, out=self._buffer)
        t1 = time.perf_counter()
        raw = self.backend.run(enc.bev)
        t2 = time.perf_counter()
        assert enc.heights is not None  # BEVEncoder.encode_window always sets them
        if finite.all():
            cells, heights = enc.cells, enc.heights
        else:  # every point of the input: the non-finite ones outside, without a height
            cells = np.full(len(finite), -1, dtype=np.int64)
            cells[finite] = enc.cells
            heights = np.full(len(finite), np.nan, dtype=np.float32)
            heights[finite] = enc.heights
        decoded: dict[str, dict[str, np.ndarray]] = {}
        points_out: dict[str, dict[str, np.ndarray]] = {}
        threads = torch.get_num_threads()
        try:  # a few hundred thousand elements: a thread pool only adds wake-up latency
            torch.set_num_threads(1)
            with torch.inference_mode():
                cell_index, point_z = torch.from_numpy(cells), torch.from_numpy(heights)
                for name, task in self.tasks.items():
                    outputs = {k: torch.from_numpy(raw[n]) for k, n in self.groups[name].items()}
                    one = {k: v[0] for k, v in task.decode(outputs).items()}
                    one = task.refine(one, cell_index, point_z)
                    decoded[name] = {k: v.numpy() for k, v in one.items()}
                    points_out[name] = {
                        k: v.numpy()
                        for k, v in task.point_outputs(one, cell_index, point_z).items()
                    }
        finally:
            torch.set_num_threads(threads)
        self._past.append((window.frames[0], window.poses[0]))
        self._pose_source = source
        t3 = time.perf_counter()
        timings = {"odometry": (t0 - t_odo) * 1e3} if source == "odometry" else {}
        return StreamResult(
            decoded=decoded,
            points=points_out,
            raw={name: value[0] for name, value in raw.items()},
            cells=cells,
            padded=window.padded,
            timings_ms={
                **timings,
                "preprocess": (t1 - t0) * 1e3,
                "model": (t2 - t1) * 1e3,
                "decode": (t3 - t2) * 1e3,
            },
            dropped=int(len(finite) - np.count_nonzero(finite)),
            pose=window.poses[0].copy(),
        )

    def write(self, result: StreamResult, meta: Mapping[str, Any], root: Path) -> list[Path]:
        """Every task's prediction files of one scan under ``root`` (``Task.write_predictions``;
        ``meta``: ``sequence`` and ``frame``), e.g. motion's
        ``root/sequences/<seq>/predictions/<frame>.label``. Returns the paths written."""
        written: list[Path] = []
        for name, task in self.tasks.items():
            decoded = {k: torch.from_numpy(np.asarray(v)) for k, v in result.decoded[name].items()}
            points = {k: torch.from_numpy(np.asarray(v)) for k, v in result.points[name].items()}
            written += task.write_predictions(decoded, points, meta, root)
        return written


#: The earlier name of ``StreamingPredictor`` (it segmented motion only).
StreamingSegmenter = StreamingPredictor
