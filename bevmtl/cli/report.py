"""``bevmtl-report``: turn a Hydra multirun folder into a results table (Markdown and CSV).

    bevmtl-train -m 'experiment=glob(ablation_*)'
    bevmtl-report multirun/ablation/2026-12-14_06-00-00
    bevmtl-report multirun/... --metrics val/motion/bev_iou val/motion/point_iou

Each run folder (``<sweep dir>/<job number>/``) holds Hydra's ``.hydra/config.yaml`` and
``overrides.yaml`` and, when the run finished, the ``metrics.json`` that ``bevmtl-train`` writes.
A row per run: its label (the config's ``label``, else its overrides), ``ok`` or ``failed``
(no ``metrics.json``; the last error line of its log is shown), the configuration that differs
from the other runs (every flattened key whose value is not the same in all runs), and the
metrics. The table is printed and written atomically as ``results.md`` and ``results.csv`` in the
sweep folder.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from bevmtl.cli.common import cli_errors
from bevmtl.fileio import atomic_write_text

__all__ = ["RunResult", "collect", "format_csv", "format_markdown", "main"]

#: Metrics shown by default (those a run has; ``best_model_score`` is the monitored metric's best
#: value, the one the best checkpoint was kept for).
DEFAULT_METRICS: tuple[str, ...] = (
    "best_model_score",
    "val/motion/bev_iou",
    "val/motion/bev_iou_skip_empty",
    "val/motion/point_iou",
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
        metrics: what ``metrics.json`` holds.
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


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return f"{value:.4f}" if abs(value) < 1000 else f"{value:.0f}"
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


@cli_errors("bevmtl-report")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bevmtl-report", description=__doc__.splitlines()[0])
    ap.add_argument("sweep_dir", type=Path, help="a Hydra multirun folder (hydra.sweep.dir)")
    ap.add_argument("--metrics", nargs="+", default=None, help="metric names to show")
    ap.add_argument("--name", default="results", help="file name stem of the tables")
    args = ap.parse_args(argv)
    try:
        runs = collect(args.sweep_dir)
    except ValueError as err:
        ap.error(str(err))
    markdown = format_markdown(runs, args.metrics)
    atomic_write_text(args.sweep_dir / f"{args.name}.md", markdown)
    atomic_write_text(args.sweep_dir / f"{args.name}.csv", format_csv(runs, args.metrics))
    print(markdown, end="")
    failed = sum(r.status != "ok" for r in runs)
    print(f"\n{len(runs)} runs, {failed} failed; wrote {args.sweep_dir / args.name}.md and .csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
