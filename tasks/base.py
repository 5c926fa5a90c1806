"""The Task contract: everything training, evaluation, export, streaming and pictures need.

A task is an ``nn.Module`` that owns one head on the shared backbone, its targets, loss terms,
metrics and decoding. The framework reaches a task only through the methods below (no
``getattr`` for optional hooks, no task names in framework code), so a task may live in another
installed package (a plugin; see the README's "Writing a task plugin").

Shapes: ``B`` samples, ``T`` frames, ``C`` BEV channels, ``H x W`` cells of the grid (rows along
x, columns along y; DESIGN.md §2), ``N`` points of frame t.

Training (``bevmtl.training.BEVMTLModule``), per step and task:

1. ``targets = task.build_targets(batch)``: ``None`` when no sample of the batch carries this
   task's labels (then: no loss, no metric).
2. ``outputs = task(features, batch)``: raw maps ``dict[str, (B, ., H', W')]`` (logits) from the
   backbone's named features (``None`` without a backbone) and the batch (``bev (B, T, C, H,
   W)``).
3. ``task.loss(outputs, targets) -> {"loss_<term>": scalar}``, summed and weighted by the module.
4. ``task.update(task.metrics_for(stage), outputs, targets)``; at the end of each epoch the
   module logs ``task.summarize(task.metrics_for(stage))`` as ``<stage>/<task>/<name>``.

Before fitting, ``task.prepare_fit(datamodule)`` may read statistics of the training data
(class frequencies for a weighted loss). ``task.data_request()`` tells the data module which
labels the samples must carry (boxes of some classes, extra per-sample fields computed in the
data workers by a picklable ``SampleFields``).

Deployment and pictures use one decoding path, the torch-only ``decode``:

* ``decode(outputs) -> dict[str, (B, ...)]`` (batched; training metrics use it too);
* ``refine(decoded, cells, heights)``: one sample's decoded cells revised by the points of
  frame t (``cells``, ``heights`` as below; default: unchanged). Every path that has the
  points (metrics, evaluation, streaming, pictures) calls it on ``one_sample(decode(...), b)``
  before the calls below, so a cell map that a point rule trims is the map every output shows;
* ``point_outputs(decoded, cells, heights)``: per-point values of one sample back-projected
  from its cells (``cells (N,)`` flat cell index, ``-1`` outside the grid; ``heights (N,)``
  each point's z [m] in frame t's LiDAR frame, NaN for a point the reader dropped, or None
  where the caller has none);
* ``write_predictions(decoded, points, meta, root)``: prediction files of one sample;
* ``draw(decoded, sample)``: picture panels (and boxes) of one sample, its labels alone when
  ``decoded`` is None;
* ``export_info()``: what a deployment manifest records of the task (classes, decode rule);
* ``decode_options()`` / ``set_decode_options(options)``: the operating point of ``decode``
  (thresholds), changeable after training; the manifest records it;
* ``report_masks(decoded, batch, b)``: a binary per-frame confusion for the evaluation report;
* ``merge_mirrored(outputs, mirrored)``: the rule of test-time mirroring
  (``MultiTaskModel.set_test_time_augmentation("mirror", grid)``): raw outputs that average a
  window and its mirror image across the grid's centre line (y -> -y); a task without one
  (the default) cannot run mirrored;
* ``merge_shifted(outputs, shifted)``: the rule of test-time shifting (``shift``): raw outputs
  that average a window and the window moved by one cell; a task without one (the default)
  cannot run shifted.

``decoded`` there is one sample's slice of ``decode``'s output (``one_sample``).
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn
from torchmetrics import MetricCollection

from bevmtl.data.requests import DataRequest, SampleFields

__all__ = [
    "STAGES",
    "DataRequest",
    "Drawing",
    "Panel",
    "SampleFields",
    "StageMetrics",
    "Task",
    "cell_values",
    "log_add_exp",
    "log_sigmoid",
    "mean_sigmoid_logits",
    "mean_softmax_logits",
    "one_sample",
]

#: Stages that get their own metric collection.
STAGES: tuple[str, ...] = ("train", "val", "test")

#: A picture panel: a title and an ``(H', W', 3) uint8`` RGB image ready to show, forward (+x)
#: up and +y to the left, as ``bevmtl.viz``'s ``mask_rgb``/``frames_rgb`` give it.
Panel = tuple[str, npt.NDArray[np.uint8]]


@dataclass
class Drawing:
    """What a task draws of one sample: panels, and boxes to outline on every panel.

    Attributes:
        panels: ``(title, (H', W', 3) uint8)`` images, forward up (``Panel``).
        boxes: name -> ``(K, 7)`` boxes x, y, z, l, w, h, yaw (LiDAR frame of frame t, metres,
            radians).
    """

    panels: list[Panel] = field(default_factory=list)
    boxes: dict[str, npt.NDArray[np.float64]] = field(default_factory=dict)


class StageMetrics(nn.ModuleDict):
    """``nn.ModuleDict`` stage -> ``MetricCollection``, indexed by stage name.

    ``nn.Module.train`` is a method, so a plain ``ModuleDict`` refuses the key ``"train"``; the
    collections are registered as ``<stage>_metrics`` and read back as ``metrics["train"]``.
    """

    _SUFFIX = "_metrics"

    def __init__(self, collections: Mapping[str, MetricCollection]) -> None:
        super().__init__()
        for stage, collection in collections.items():
            self[stage] = collection

    def __getitem__(self, stage: str) -> MetricCollection:
        try:
            return self._modules[stage + self._SUFFIX]  # type: ignore[return-value]
        except KeyError:
            raise KeyError(f"no metrics for stage {stage!r}; stages: {list(self)}") from None

    def __setitem__(self, stage: str, module: nn.Module) -> None:
        self.add_module(stage + self._SUFFIX, module)

    def __delitem__(self, stage: str) -> None:
        del self._modules[stage + self._SUFFIX]

    def __contains__(self, stage: object) -> bool:
        return isinstance(stage, str) and stage + self._SUFFIX in self._modules

    def __iter__(self) -> Iterator[str]:
        return iter([k.removesuffix(self._SUFFIX) for k in self._modules])

    def keys(self) -> list[str]:  # type: ignore[override]
        return list(self)

    def items(self) -> list[tuple[str, MetricCollection]]:  # type: ignore[override]
        return [(stage, self[stage]) for stage in self]

    def values(self) -> list[MetricCollection]:  # type: ignore[override]
        return [self[stage] for stage in self]


def cell_values(grid_map: Tensor, cells: Tensor, outside: float | bool) -> Tensor:
    """Per-point values ``(N,)`` of a per-cell map: each point takes its cell's value.

    Args:
        grid_map: ``(H, W)`` values of the cells of frame t (rows along x, columns along y).
        cells: ``(N,) int64`` flat cell index ``row * W + col`` of each point, -1 outside the
            grid (or dropped).
        outside: the value of the points with cell -1.

    Gathers and masks without boolean indexing, so the same code runs in deployment.
    """
    if grid_map.ndim != 2 or cells.ndim != 1:
        raise ValueError(
            f"expected a map (H, W) and cells (N,), got {tuple(grid_map.shape)}, "
            f"{tuple(cells.shape)}"
        )
    flat = grid_map.reshape(-1)
    cells = cells.to(device=flat.device, dtype=torch.long)
    if cells.numel() and (int(cells.max()) >= flat.numel() or int(cells.min()) < -1):
        raise ValueError(
            f"cell indices must lie in [-1, {flat.numel() - 1}] for a {tuple(grid_map.shape)} "
            f"grid, got [{int(cells.min())}, {int(cells.max())}]"
        )
    picked = flat[cells.clamp(min=0)]
    return torch.where(cells >= 0, picked, torch.full_like(picked, outside))


def log_add_exp(x: Tensor, y: Tensor) -> Tensor:
    """``log(exp(x) + exp(y))`` elementwise, as ``max + log(1 + exp(-|x - y|))``: finite for
    any finite inputs in float16 too (an exported ``ReduceLogSumExp`` may exponentiate
    unshifted, and ``exp`` of a log-probability below about -17 is 0 in float16)."""
    return torch.maximum(x, y) + torch.log(1.0 + torch.exp(-(x - y).abs()))


def log_sigmoid(x: Tensor) -> Tensor:
    """``log(sigmoid(x))`` elementwise, as ``min(x, 0) - log(1 + exp(-|x|))``: finite in float16
    (a plain softplus overflows there above about 11)."""
    return torch.clamp(x, max=0.0) - torch.log(1.0 + torch.exp(-x.abs()))


def _log_mean_exp(logs: Sequence[Tensor]) -> Tensor:
    """``log(sum_i exp(l_i))`` elementwise over equal-shape tensors, folded pairwise with
    ``log_add_exp`` (float16-safe); ``log N`` above the log of the mean, a constant that
    softmax and logit differences ignore."""
    if not logs:
        raise ValueError("no views to merge")
    out = logs[0]
    for other in logs[1:]:
        out = log_add_exp(out, other)
    return out


def mean_softmax_logits(*logits: Tensor, dim: int = 1) -> Tensor:
    """Logits whose softmax over ``dim`` is the mean of the views' (``logits``: one or more
    tensors of one shape): the log of the averaged class probabilities, up to a constant
    (``log N``) that softmax and logit differences ignore, from the log-softmaxes
    (``log_add_exp``), so no probability underflows to ``log 0``; for ``Task.merge_views`` and
    ``Task.merge_mirrored`` of class-logit maps."""
    return _log_mean_exp([x.float().log_softmax(dim) for x in logits])


def mean_sigmoid_logits(*logits: Tensor) -> Tensor:
    """Logits whose sigmoid is the mean of the views' sigmoids (one or more tensors of one
    shape): ``log(mean p) - log(mean (1 - p))``, each from log-sigmoids, so a sure cell stays
    finite."""
    present = _log_mean_exp([log_sigmoid(x.float()) for x in logits])
    absent = _log_mean_exp([log_sigmoid(-x.float()) for x in logits])
    return present - absent


def one_sample(decoded: Mapping[str, Tensor], b: int) -> dict[str, Tensor]:
    """Sample ``b``'s slice of a batched ``decode`` output (every value indexed on dim 0)."""
    return {k: v[b] for k, v in decoded.items()}


def _parse_bool(value: Any) -> bool:
    """A decode option's bool from a bool or the words a command line gives (``true``/``false``,
    ``1``/``0``, ``yes``/``no``); ``ValueError`` otherwise (``bool("false")`` is true)."""
    if isinstance(value, bool):
        return value
    words = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
    key = str(value).strip().lower()
    if key not in words:
        raise ValueError(f"not a bool: {value!r}")
    return words[key]


class Task(nn.Module, abc.ABC):
    """Base class of every task (see the module docstring for the call order).

    Args:
        metrics_on_train: whether training updates the ``train`` metrics (off where they cost
            a decode per step, e.g. detection AP).

    The per-stage metric collections (``metrics_for(stage)``, each a ``metric_set()``) are made
    on first use, on the device of the task's parameters, so a subclass may build what its
    ``metric_set`` reads (classes, thresholds) anywhere in its ``__init__``. Metric states are
    not part of the ``state_dict``.
    """

    def __init__(self, metrics_on_train: bool = True) -> None:
        super().__init__()
        self.metrics_on_train = bool(metrics_on_train)

    # ------------------------------------------------------------------ construction

    def bind(self, backbone_channels: Mapping[str, int] | None) -> None:
        """Build what depends on the shared backbone, once, before any forward: typically the
        head from a ``_partial_`` config with its input widths from ``backbone_channels`` (the
        backbone's ``out_channels``, ``None`` without a backbone). ``MultiTaskModel`` calls it.
        Default: nothing (the head was built whole)."""

    @staticmethod
    def make_head(head: nn.Module | Callable[..., nn.Module], **derived: Any) -> nn.Module:
        """``head`` itself when it is a module, else ``head(**derived)`` (a head factory, e.g. a
        Hydra ``_partial_`` config; the keywords it was given win over ``derived``)."""
        if isinstance(head, nn.Module):
            return head
        if not callable(head):
            raise TypeError(f"head must be an nn.Module or a factory of one, got {head!r}")
        given = dict(getattr(head, "keywords", {}) or {})
        built = head(**{k: v for k, v in derived.items() if given.get(k) is None})
        if not isinstance(built, nn.Module):
            raise TypeError(f"the head factory returned {type(built).__name__}, not an nn.Module")
        return built

    def feature_head(
        self,
        head: nn.Module | Callable[..., nn.Module],
        backbone_channels: Mapping[str, int] | None,
        feature_key: str,
        **derived: Any,
    ) -> nn.Module:
        """The head (``make_head``) of a task that reads one backbone map, ``feature_key``: its
        ``in_channels`` is that map's width, ``derived`` adds the task's own (``num_classes``).
        A one-line ``ValueError`` when the model has no such backbone map."""
        if not isinstance(head, nn.Module) and (
            backbone_channels is None or feature_key not in backbone_channels
        ):
            raise ValueError(
                f"{type(self).__name__} needs the backbone's {feature_key!r} features: select a "
                "backbone (backbone=bevdetnet)"
            )
        width = (
            {} if backbone_channels is None else {"in_channels": backbone_channels.get(feature_key)}
        )
        return self.make_head(head, **width, **derived)

    # ------------------------------------------------------------------ training

    @abc.abstractmethod
    def build_targets(self, batch: Mapping[str, Any]) -> dict[str, Any] | None:
        """This task's targets of a collated batch, or ``None`` when it has none of its labels."""

    @abc.abstractmethod
    def forward(
        self, features: Mapping[str, Tensor] | None, batch: Mapping[str, Any]
    ) -> dict[str, Tensor]:
        """Raw output maps from the backbone's named ``features`` and the ``batch``."""

    @abc.abstractmethod
    def loss(self, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]) -> dict[str, Tensor]:
        """Weighted loss terms ``{"loss_<term>": scalar}``; their sum is the task's loss."""

    @abc.abstractmethod
    def decode(self, outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Predictions of a batch of raw outputs (torch only; the one decoding path)."""

    def decode_options(self) -> dict[str, Any]:
        """The settings of ``decode`` a user may change after training (an operating point: a
        probability or score threshold), with their current values (default: none). Evaluation
        (``decode.<task>.<name>=``), streaming inference (``--decode``) and the export manifest
        read and apply them."""
        return {}

    def forward_decode_options(self) -> tuple[str, ...]:
        """The names among ``decode_options`` that act in ``forward`` rather than in ``decode``
        (default: none). Whoever changes one of them must run the network again before decoding
        (``bevmtl-eval``'s operating-point sweep does); the others change ``decode`` alone."""
        return ()

    def set_decode_options(self, options: Mapping[str, Any]) -> None:
        """Change ``decode_options`` by name: each value is cast to the current value's type and
        set as an attribute (a subclass validates it in a property setter). ``ValueError``, one
        line naming the task's options, for an unknown name or a value that does not cast."""
        known = self.decode_options()
        for key, value in options.items():
            if key not in known:
                raise ValueError(
                    f"{type(self).__name__} has no decode option {key!r}; it has "
                    f"{sorted(known) or 'none'}"
                )
            kind = type(known[key])
            try:
                cast = _parse_bool(value) if kind is bool else kind(value)
            except (TypeError, ValueError):
                article = "an" if kind.__name__[0] in "aeiou" else "a"
                raise ValueError(
                    f"{type(self).__name__} decode option {key}={value!r}: "
                    f"not {article} {kind.__name__}"
                ) from None
            setattr(self, key, cast)

    # ------------------------------------------------------------------ metrics

    @abc.abstractmethod
    def metric_set(self) -> MetricCollection:
        """A fresh collection of this task's metrics (training stages and export evaluation)."""

    @abc.abstractmethod
    def update(
        self, metrics: MetricCollection, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]
    ) -> None:
        """Accumulate one batch's raw ``outputs`` against its ``targets`` into ``metrics``."""

    def summarize(self, metrics: MetricCollection) -> dict[str, Tensor]:
        """Scalar figures of ``metrics``: each metric's value under its name, or the items of a
        dict-valued metric under their own keys. Synchronises across DDP ranks (a collective)."""
        out: dict[str, Tensor] = {}
        for name, metric in metrics.items():
            value = metric.compute()
            if isinstance(value, Mapping):
                out.update({str(k): torch.as_tensor(v) for k, v in value.items()})
            else:
                out[name] = torch.as_tensor(value)
        return out

    @property
    def metrics(self) -> StageMetrics:
        """``StageMetrics`` stage -> this task's ``metric_set()`` (made on first use)."""
        if "stage_metrics" not in self._modules:
            made = StageMetrics({stage: self.metric_set() for stage in STAGES})
            param = next(self.parameters(), None)
            if param is not None:
                made.to(param.device)
            self.add_module("stage_metrics", made)
        stage_metrics = self._modules["stage_metrics"]
        assert isinstance(stage_metrics, StageMetrics)
        return stage_metrics

    def metrics_for(self, stage: str) -> MetricCollection:
        """The collection of ``stage`` (``train``, ``val`` or ``test``)."""
        return self.metrics[stage]

    def update_metrics(
        self, stage: str, outputs: Mapping[str, Tensor], targets: Mapping[str, Any] | None
    ) -> None:
        """``update`` of the stage's collection; a no-op without targets."""
        if targets is not None:
            self.update(self.metrics_for(stage), outputs, targets)

    # ------------------------------------------------------------------ data

    def data_request(self) -> DataRequest:
        """Labels the samples must carry for this task (default: nothing beyond the batch)."""
        return DataRequest()

    def prepare_fit(self, datamodule: Any) -> None:
        """Read statistics of the training data before fitting (default: nothing)."""

    # ------------------------------------------------------------------ deployment

    def refine(
        self, decoded: Mapping[str, Tensor], cells: Tensor, heights: Tensor | None = None
    ) -> dict[str, Tensor]:
        """One decoded sample revised by the points of frame t (``cells (N,)``, ``heights
        (N,)`` z [m] in frame t's LiDAR frame, or None): its keys with the same shapes, plus
        any per-cell map the task derived from the points (default: unchanged). The result
        is what ``point_outputs``, ``report_masks``, ``draw`` and the prediction files get."""
        return dict(decoded)

    def point_outputs(
        self, decoded: Mapping[str, Tensor], cells: Tensor, heights: Tensor | None = None
    ) -> dict[str, Tensor]:
        """Per-point values ``{key: (N, ...)}`` of one decoded sample (default: none), from
        each point's cell ``cells (N,)`` and, for a rule that needs more than its cell, its
        z ``heights (N,)`` [m] in frame t's LiDAR frame (module docstring)."""
        return {}

    def write_predictions(
        self,
        decoded: Mapping[str, Tensor],
        points: Mapping[str, Tensor],
        meta: Mapping[str, Any],
        root: Path,
    ) -> list[Path]:
        """Write one sample's prediction files under ``root`` (``meta``: sequence, frame, ...);
        returns the paths written (default: none)."""
        return []

    def draw(self, decoded: Mapping[str, Tensor] | None, sample: Mapping[str, Any]) -> Drawing:
        """Pictures of one sample: its labels, and with ``decoded`` the prediction (default:
        nothing)."""
        return Drawing()

    def report_masks(
        self, decoded: Mapping[str, Tensor], batch: Mapping[str, Any], b: int
    ) -> tuple[Tensor, Tensor] | None:
        """``(predicted positive mask (H, W) bool, labels (H, W) 0/1/255)`` of sample ``b`` for
        the per-frame evaluation report (``bevmtl.report``), or None (default: no report)."""
        return None

    def export_info(self) -> dict[str, Any]:
        """What a deployment manifest records of this task (classes, decode rule)."""
        return {}

    def merge_mirrored(
        self, outputs: Mapping[str, Tensor], mirrored: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """Raw outputs that average a window with its mirror image (test-time mirroring).

        Args:
            outputs: this task's raw outputs ``{key: (B, ., H', W')}`` of the windows.
            mirrored: its raw outputs of the same windows mirrored across the grid's centre line
                (BEV columns reversed: y -> -y in the LiDAR frame), with the columns of every
                map already reversed back, so cell ``(r, c)`` of both describes the same place.
                What is left to the task is what the mirror does to the *values* (a lateral
                offset or a heading changes sign) and how two views are averaged.

        Returns raw outputs of ``outputs``' keys and shapes that ``decode``, ``loss`` and the
        metrics read as they read ``forward``'s (e.g. log-probabilities as logits). It runs in the
        exported graph, so it must be torch only and traceable. The default raises
        ``NotImplementedError``: a task has no mirror rule unless it states one.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no test-time mirror rule (Task.merge_mirrored)"
        )

    def merge_shifted(
        self, outputs: Mapping[str, Tensor], shifted: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """Raw outputs that average a window with the window moved by one cell (test-time
        shifting, ``bevmtl.models.multitask.shift_cells``).

        Args:
            outputs: this task's raw outputs ``{key: (B, ., H, W)}`` of the windows, on the
                input's cells (stride 1: the model refuses a shift otherwise).
            shifted: its raw outputs of the shifted windows, already moved back onto the same
                cells (``unshift_cells``: cell ``(r, c)`` of both describes the same place; the
                last row and column, which the shifted view did not see, repeat ``outputs``).

        A whole-cell move leaves alone every value that is relative to its cell (a class, a
        sub-cell offset, a size, a heading); a task states this rule only if that holds for all
        of its outputs, typically as ``merge_views([outputs, shifted])``. Returns raw outputs of
        ``outputs``' keys and shapes, torch only and traceable (it runs in the exported graph).
        The default raises ``NotImplementedError``.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no test-time shift rule (Task.merge_shifted)"
        )

    def merge_views(self, views: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """Raw outputs that average several views of the same windows (the members of a
        ``bevmtl.models.ensemble.ModelEnsemble``; ``merge_mirrored`` once it has mapped the
        mirror's values back).

        Args:
            views: two or more raw-output dicts of this task ``{key: (B, ., H', W')}`` with the
                same keys and shapes, cell ``(r, c)`` and every value meaning the same in all.

        Returns raw outputs of the first view's keys (in its order) and shapes that ``decode``,
        ``loss`` and the metrics read as they read ``forward``'s. Torch only and traceable (it
        runs in an exported graph). The default raises ``NotImplementedError``: a task has no
        view rule unless it states one.
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no rule for merging views (Task.merge_views)"
        )

    @classmethod
    def ensembles(cls) -> bool:
        """Whether this task states a view rule (overrides ``merge_views``): whether it can be
        part of a ``ModelEnsemble``."""
        return cls.merge_views is not Task.merge_views

    @classmethod
    def mirrors(cls) -> bool:
        """Whether this task states a test-time mirror rule (overrides ``merge_mirrored``)."""
        return cls.merge_mirrored is not Task.merge_mirrored

    @classmethod
    def shifts(cls) -> bool:
        """Whether this task states a test-time shift rule (overrides ``merge_shifted``)."""
        return cls.merge_shifted is not Task.merge_shifted
