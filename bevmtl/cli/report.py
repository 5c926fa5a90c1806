"""``bevmtl-report``: turn a Hydra multirun folder into a results table (Markdown and CSV).

    bevmtl-train -m 'experiment=glob(ablation_*)'
    bevmtl-report multirun/ablation/2026-12-14_06-00-00
    bevmtl-report multirun/... --metrics val/motion/bev_iou val/motion/point_iou

Each run folder (``<sweep dir>/<job number>/``) holds Hydra's ``.hydra/config.yaml`` and
``overrides.yaml`` and, when the run finished, the ``metrics.json`` that ``bevmtl-train`` writes,
plus the real-scan figures of ``real_composite.json`` where ``bevmtl-composite runs`` scored it.
A row per run: its label (the config's ``label``, else its overrides), ``ok`` or ``failed``
(no ``metrics.json``; the last error line of its log is shown), the configuration that differs
from the other runs (every flattened key whose value is not the same in all runs), and the
metrics. The table is printed and written atomically as ``results.md`` and ``results.csv`` in the
sweep folder.

Repeated runs (the same rows with several seeds) are aggregated with ``--aggregate``:

    bevmtl-train -m 'experiment=glob(ablation_*)' seed=0,1,2
    bevmtl-report multirun/ablation/2026-12-14_06-00-00 --aggregate seed

Runs that agree on every differing key except the aggregated ones (flattened keys such as
``seed``) form a group, in the order of their first run. A row per group: its label (the first
run's, without the overrides of the aggregated keys when it falls back to the overrides),
``ok / runs``, the configuration that still differs, and per metric ``mean ± std`` over the ok runs
(sample standard deviation; the bare value for one run). Failed runs are counted, not averaged.
The CSV has ``<metric>_mean``, ``_std``, ``_min``, ``_max`` and ``_n`` columns. A key that no run
has is an error.
"""

from __future__ import annotations

import argparse
import csv
import difflib
import io
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bevmtl.cli.common import cli_errors
from bevmtl.cli.composite import REAL_METRICS
from bevmtl.errors import BEVMTLError
from bevmtl.fileio import atomic_write_text

log = logging.getLogger(__name__)

__all__ = [
    "GroupResult",
    "MetricStats",
    "ReportError",
    "RunResult",
    "aggregate",
    "collect",
    "format_csv",
    "format_group_csv",
    "format_group_markdown",
    "format_markdown",
    "main",
]

#: Metrics shown by default (those a run has; ``best_model_score`` is the monitored metric's best
#: value, the one the best checkpoint was kept for).
DEFAULT_METRICS: tuple[str, ...] = (
    "best_model_score",
    "val/motion/bev_iou",
    "val/motion/bev_iou_skip_empty",
    "val/motion/point_iou",
    "real/moving_iou",
    "real/recall",
    "real/fp_per_scan",
    "real/static_fp_per_scan",
    "model/parameters",
    "time/fit_s",
)
#: Keys left out of the configuration difference: paths and bookkeeping that differ per run.
IGNORED_PREFIXES: tuple[str, ...] = ("paths.", "hydra.", "ckpt_path", "label")


@dataclass
class RunResult:
    """One run of a sweep.

    Attributes:
        path: the run folder; job: Hydra's job number (the folder name when numeric).
        label: the config's ``label`` or the run's overrides.
        status: ``"ok"`` or ``"failed"``; error: why a run failed (its last error line).
        config: the run's composed config, flattened to ``dotted.key -> value``.
        overrides: the command-line overrides of the run.
        metrics: what ``metrics.json`` holds, and the ``real/...`` figures of
            ``real_composite.json`` (``bevmtl-composite runs``) where the run has one.
    """

    path: Path
    job: int
    label: str
    status: str
    error: str = ""
    config: dict[str, Any] = field(default_factory=dict)
    overrides: list[str] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    difference: dict[str, Any] = field(default_factory=dict)


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """``dotted.key -> value`` of every leaf, plus a summary entry for every mapping (its
    ``_target_``'s class name in angle brackets, else ``{...}``), so that a subtree that is
    null in one run and a config in another shows up as that one key."""
    if isinstance(node, Mapping):
        out: dict[str, Any] = {}
        if prefix:
            target = node.get("_target_")
            out[prefix[:-1]] = f"<{str(target).rsplit('.', 1)[-1]}>" if target else "{...}"
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: json.dumps(node) if isinstance(node, list) else node}


def _last_error(run: Path) -> str:
    """The last line that looks like an error in the run's logs, or a generic reason."""
    for log in sorted(run.glob("*.log")):
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines()]
        hits = [ln for ln in lines if "Error" in ln or "Exception" in ln]
        if hits:
            return hits[-1][-300:]
    return "no metrics.json (the run did not finish)"


def _real_metrics(path: Path) -> dict[str, Any]:
    """The ``real/...`` figures of a run's ``real_composite.json``; none (and a warning naming
    the file) where it is missing, unreadable or not such a record: the run's own metrics stand
    without them."""
    if not path.exists():
        return {}
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        log.warning("%s: unreadable, its real-scan figures are left out (%s)", path, err)
        return {}
    if not isinstance(record, dict):
        log.warning("%s: not a JSON object, its real-scan figures are left out", path)
        return {}
    return {k: v for k, v in record.items() if k.startswith("real/")}


def _read_run(run: Path) -> RunResult:
    hydra_dir = run / ".hydra"
    try:
        config = yaml.safe_load((hydra_dir / "config.yaml").read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise ValueError(
            f"{hydra_dir / 'config.yaml'}: cannot read the run's config ({err})"
        ) from err
    overrides_path = hydra_dir / "overrides.yaml"
    overrides = yaml.safe_load(overrides_path.read_text()) if overrides_path.exists() else []
    job = int(run.name) if run.name.isdigit() else -1
    label = str(config.get("label") or " ".join(overrides or []) or run.name)
    metrics_path = run / "metrics.json"
    result = RunResult(run, job, label, "failed", config=_flatten(config), overrides=overrides)
    if metrics_path.exists():
        try:
            result.metrics = json.loads(metrics_path.read_text())
            result.status = "ok"
        except json.JSONDecodeError as err:
            result.error = f"{metrics_path}: not JSON ({err})"
        if result.status == "ok":
            result.metrics.update(_real_metrics(run / REAL_METRICS))
    else:
        result.error = _last_error(run)
    return result


def collect(sweep_dir: str | Path) -> list[RunResult]:
    """Every run of a multirun folder, in job order, with its configuration difference."""
    root = Path(sweep_dir)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder (expected a Hydra multirun folder)")
    runs = sorted(
        (_read_run(p.parent.parent) for p in root.glob("*/.hydra/config.yaml")),
        key=lambda r: (r.job, r.path.name),
    )
    if not runs:
        raise ValueError(f"{root}: no runs (no <job>/.hydra/config.yaml below it)")
    keys = sorted({k for r in runs for k in r.config})
    differing: list[str] = []
    for key in keys:
        if key.startswith(IGNORED_PREFIXES):
            continue
        # below a key that already differs (e.g. null in one run, a config in another) the
        # details would only repeat it
        if any(key.startswith(f"{d}.") for d in differing):
            continue
        values = [r.config.get(key, "<absent>") for r in runs]
        if any(v != values[0] for v in values):
            differing.append(key)
            for r, v in zip(runs, values, strict=True):
                r.difference[key] = v
    return runs


def _metric_names(runs: Sequence[RunResult], wanted: Sequence[str] | None) -> list[str]:
    if wanted:
        return list(wanted)
    present = {k for r in runs for k in r.metrics}
    return [m for m in DEFAULT_METRICS if m in present]


def _decimals(value: float) -> int:
    """Decimals a metric is printed with: four below 1000 (IoUs, losses), none above (counts)."""
    return 4 if abs(value) < 1000 else 0


def _fmt(value: Any, decimals: int | None = None) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.{_decimals(value) if decimals is None else decimals}f}"
    return "" if value is None else str(value)


def _rows(runs: Sequence[RunResult], metrics: Sequence[str]) -> list[list[str]]:
    rows = []
    for r in runs:
        diff = "; ".join(f"{k}={'null' if v is None else _fmt(v)}" for k, v in r.difference.items())
        status = r.status if r.status == "ok" else f"failed: {r.error}"
        rows.append([str(r.job), r.label, status, diff, *(_fmt(r.metrics.get(m)) for m in metrics)])
    return rows


def format_markdown(runs: Sequence[RunResult], metrics: Sequence[str] | None = None) -> str:
    """The table as Markdown (one row per run)."""
    names = _metric_names(runs, metrics)
    header = ["job", "run", "status", "config difference", *names]

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in _rows(runs, names)]
    return "\n".join(lines) + "\n"


def format_csv(runs: Sequence[RunResult], metrics: Sequence[str] | None = None) -> str:
    """The table as CSV (metrics unformatted)."""
    names = _metric_names(runs, metrics)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["job", "run", "status", "error", "config difference", "path", *names])
    for r in runs:
        diff = "; ".join(f"{k}={v}" for k, v in r.difference.items())
        writer.writerow(
            [
                r.job,
                r.label,
                r.status,
                r.error,
                diff,
                str(r.path),
                *(r.metrics.get(m) for m in names),
            ]
        )
    return buf.getvalue()


# ----------------------------------------------------------------------------- aggregation


class ReportError(BEVMTLError):
    """A bad request to the report (an ``--aggregate`` key that no run has)."""


@dataclass(frozen=True)
class MetricStats:
    """One metric over the ok runs of a group.

    Attributes:
        n: how many ok runs have a finite number for the metric (the others are left out).
        mean, min, max: over those runs (None when ``n == 0``).
        std: the sample standard deviation (``ddof=1``; None when ``n < 2``).
    """

    n: int
    mean: float | None = None
    std: float | None = None
    min: float | None = None
    max: float | None = None


@dataclass
class GroupResult:
    """Runs that differ only in the aggregated keys (e.g. the seeds of one Table 2 row).

    Attributes:
        label: the label of the group's first run (see :func:`aggregate`).
        difference: the configuration that differs between the groups (the runs' differing keys
            without the aggregated ones).
        runs: the group's runs, in job order, failed ones included.
    """

    label: str
    difference: dict[str, Any]
    runs: list[RunResult] = field(default_factory=list)

    @property
    def ok(self) -> list[RunResult]:
        """The runs that finished (have a ``metrics.json``)."""
        return [r for r in self.runs if r.status == "ok"]

    def stats(self, metric: str) -> MetricStats:
        """``metric`` over the ok runs; failed runs and non-numeric or non-finite values are
        left out (``n`` says how many values went in)."""
        values = [
            float(v)
            for r in self.ok
            if isinstance(v := r.metrics.get(metric), int | float)
            and not isinstance(v, bool)
            and math.isfinite(v)
        ]
        n = len(values)
        if n == 0:
            return MetricStats(0)
        mean = math.fsum(values) / n
        std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
        return MetricStats(n, mean, std, min(values), max(values))


def _is_under(key: str, prefixes: Sequence[str]) -> bool:
    return any(key == p or key.startswith(f"{p}.") for p in prefixes)


def _override_key(override: str) -> str:
    """The config key of a command-line override (``++seed=1``, ``~seed`` -> ``seed``)."""
    return override.split("=", 1)[0].lstrip("+~")


def _group_label(run: RunResult, keys: Sequence[str]) -> str:
    """The run's label; one made of its overrides loses those of the aggregated keys."""
    if run.config.get("label"):
        return run.label
    rest = [o for o in run.overrides or [] if not _is_under(_override_key(str(o)), keys)]
    return " ".join(rest) if rest else run.label


def _check_keys(runs: Sequence[RunResult], keys: Sequence[str]) -> None:
    known = {k for r in runs for k in r.config}
    unknown = [k for k in keys if k not in known]
    if not unknown:
        return
    differing = list(dict.fromkeys(k for r in runs for k in r.difference))
    hints = difflib.get_close_matches(unknown[0], sorted(known), n=3, cutoff=0.6)
    few = list(dict.fromkeys([*hints, *differing]))[:8] or sorted(known)[:8]
    raise ReportError(
        f"--aggregate {unknown[0]}: no run has this config key (flattened, e.g. "
        f"tasks.motion.head.residual); known keys include: {', '.join(few)}"
    )


def aggregate(runs: Sequence[RunResult], keys: Sequence[str]) -> list[GroupResult]:
    """Group the runs of :func:`collect` over the flattened config ``keys`` (e.g. ``["seed"]``).

    Runs that agree on every differing key except ``keys`` (and the keys below them) form one
    group; the groups keep the order of their first run. The group's label is its first run's
    ``label``; a label made of the overrides (no ``label`` in the config) leaves out those of the
    aggregated keys.

    Raises:
        ReportError: a key that no run's config has (the message lists a few known keys).
    """
    _check_keys(runs, keys)
    groups: dict[tuple[tuple[str, str], ...], GroupResult] = {}
    for run in runs:
        rest = {k: v for k, v in run.difference.items() if not _is_under(k, keys)}
        # repr: values of different types that compare equal (1 and True) stay apart
        signature = tuple((k, repr(v)) for k, v in rest.items())
        if signature not in groups:
            groups[signature] = GroupResult(_group_label(run, keys), rest)
        groups[signature].runs.append(run)
    return list(groups.values())


def _group_metric_names(groups: Sequence[GroupResult], wanted: Sequence[str] | None) -> list[str]:
    return _metric_names([r for g in groups for r in g.runs], wanted)


def _difference_text(difference: Mapping[str, Any], formatted: bool = True) -> str:
    def value(v: Any) -> str:
        return "null" if v is None else (_fmt(v) if formatted else str(v))

    return "; ".join(f"{k}={value(v)}" for k, v in difference.items())


def _fmt_stats(stats: MetricStats) -> str:
    if stats.mean is None:
        return ""
    if stats.std is None:
        return _fmt(stats.mean)
    # the spread to the mean's decimals: "1186 ± 27", not "1186 ± 27.2450"
    places = _decimals(stats.mean) if isinstance(stats.mean, float) else None
    return f"{_fmt(stats.mean)} ± {_fmt(stats.std, places)}"


def format_group_markdown(
    groups: Sequence[GroupResult], metrics: Sequence[str] | None = None
) -> str:
    """The aggregated table as Markdown: a row per group, ``mean ± std`` per metric."""
    names = _group_metric_names(groups, metrics)
    header = ["run", "ok / runs", "config difference", *names]

    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for g in groups:
        row = [
            g.label,
            f"{len(g.ok)} / {len(g.runs)}",
            _difference_text(g.difference),
            *(_fmt_stats(g.stats(m)) for m in names),
        ]
        lines.append("| " + " | ".join(cell(c) for c in row) + " |")
    return "\n".join(lines) + "\n"


def format_group_csv(groups: Sequence[GroupResult], metrics: Sequence[str] | None = None) -> str:
    """The aggregated table as CSV: ``<metric>_mean``, ``_std``, ``_min``, ``_max`` and ``_n``
    per metric (unformatted; empty where undefined), and the job numbers of each group."""
    names = _group_metric_names(groups, metrics)
    stat_columns = [f"{m}_{s}" for m in names for s in ("mean", "std", "min", "max", "n")]
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(
        ["run", "ok", "runs", "config difference", "jobs", "failed jobs", *stat_columns]
    )
    for g in groups:
        values: list[Any] = []
        for m in names:
            st = g.stats(m)
            values += [st.mean, st.std, st.min, st.max, st.n]
        writer.writerow(
            [
                g.label,
                len(g.ok),
                len(g.runs),
                _difference_text(g.difference, formatted=False),
                ";".join(str(r.job) for r in g.runs),
                ";".join(str(r.job) for r in g.runs if r.status != "ok"),
                *values,
            ]
        )
    return buf.getvalue()


@cli_errors("bevmtl-report")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bevmtl-report", description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", type=Path, help="a Hydra multirun folder (hydra.sweep.dir)")
    ap.add_argument("--metrics", nargs="+", default=None, help="metric names to show")
    ap.add_argument("--name", default="results", help="file name stem of the tables")
    ap.add_argument(
        "--aggregate",
        nargs="+",
        default=None,
        metavar="KEY",
        help="flattened config keys to aggregate over (e.g. seed): a row per group of runs "
        "that differ only in them, with mean ± std of each metric",
    )
    args = ap.parse_args(argv)
    try:
        runs = collect(args.sweep_dir)
    except ValueError as err:
        ap.error(str(err))
    failed = sum(r.status != "ok" for r in runs)
    if args.aggregate:
        groups = aggregate(runs, args.aggregate)  # ReportError: one line via cli_errors
        markdown = format_group_markdown(groups, args.metrics)
        table_csv = format_group_csv(groups, args.metrics)
        summary = f"{len(runs)} runs in {len(groups)} groups, {failed} failed"
    else:
        markdown = format_markdown(runs, args.metrics)
        table_csv = format_csv(runs, args.metrics)
        summary = f"{len(runs)} runs, {failed} failed"
    atomic_write_text(args.sweep_dir / f"{args.name}.md", markdown)
    atomic_write_text(args.sweep_dir / f"{args.name}.csv", table_csv)
    print(markdown, end="")
    print(f"\n{summary}; wrote {args.sweep_dir / args.name}.md and .csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
