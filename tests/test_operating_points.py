"""``bevmtl-eval``'s operating-point sweep (``sweep.<task>.<option>=[...]``): every value's
figures equal those of a separate evaluation at that value, from one pass over the split."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from bevmtl.errors import ConfigError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _eval(
    compose_cfg: Any, tiny_root: Path, tiny_ckpt: Path, tiny: list[str], out: Path, *extra: str
) -> tuple[dict[str, float], Path]:
    from bevmtl.cli.eval import evaluate

    cfg = compose_cfg(
        "eval",
        [
            f"data.root={tiny_root}",
            *tiny[:6],
            f"ckpt_path={tiny_ckpt}",
            "split=val",
            "write_predictions=false",
            *extra,
        ],
        out,
    )
    return evaluate(cfg), out


def _figures(metrics: dict[str, float]) -> dict[str, float]:
    """The task's summarized figures of an evaluation (``val/motion/<name>``), losses left out."""
    prefix = "val/motion/"
    return {
        k[len(prefix) :]: v for k, v in metrics.items() if k.startswith(prefix) and "loss" not in k
    }


def test_each_swept_value_scores_as_its_own_evaluation(
    compose_cfg: Any, tiny_root: Path, tiny_ckpt: Path, tiny_overrides: list[str], tmp_path: Path
) -> None:
    args = (compose_cfg, tiny_root, tiny_ckpt, tiny_overrides)
    sweep = "+sweep.motion.threshold=[0.3,0.5,0.9]"
    metrics, out = _eval(*args, tmp_path / "sweep", sweep)
    rows = json.loads((out / "sweep.json").read_text())
    assert [(r["task"], r["option"], r["value"]) for r in rows] == [
        ("motion", "threshold", 0.3),
        ("motion", "threshold", 0.5),
        ("motion", "threshold", 0.9),
    ]
    table = (out / "sweep.md").read_text()
    assert table.startswith("| motion.threshold | ") and table.count("\n") == 5

    # the evaluation itself still decodes at the checkpoint's 0.5, and the 0.5 row is it
    plain = _figures(metrics)
    assert set(plain) == set(rows[1]["metrics"]) and "bev_iou" in plain
    for name, value in plain.items():
        assert rows[1]["metrics"][name] == pytest.approx(value, abs=1e-6), name
    for row in (rows[0], rows[2]):
        alone, _ = _eval(
            *args, tmp_path / f"t{row['value']}", f"+decode.motion.threshold={row['value']}"
        )
        for name, value in _figures(alone).items():
            assert row["metrics"][name] == pytest.approx(value, abs=1e-6), (row["value"], name)
    assert rows[0]["metrics"] != rows[2]["metrics"]  # the values do change the figures


def test_the_ground_rule_moves_the_point_figures_alone(
    compose_cfg: Any, tiny_root: Path, tiny_ckpt: Path, tiny_overrides: list[str], tmp_path: Path
) -> None:
    """``ground_clearance`` swept scores as its own evaluation at each value; the rule moves
    the point figures and, as it trims the cells to those holding a moving point, the BEV
    figures too."""
    args = (compose_cfg, tiny_root, tiny_ckpt, tiny_overrides)
    _, out = _eval(*args, tmp_path / "sweep", "+sweep.motion.ground_clearance=[0.0,0.1]")
    rows = json.loads((out / "sweep.json").read_text())
    alone = [
        _figures(_eval(*args, tmp_path / f"g{c}", f"+decode.motion.ground_clearance={c}")[0])
        for c in ("0.0", "0.1")
    ]
    for row, figures in zip(rows, alone, strict=True):
        assert set(row["metrics"]) == set(figures)
        for name, value in figures.items():
            assert row["metrics"][name] == pytest.approx(value, abs=1e-6), (row["value"], name)
    cellwise, ground = alone
    for name in ("bev_iou", "point_iou_in_grid"):
        assert ground[name] != pytest.approx(cellwise[name], abs=1e-6), name


def test_an_option_that_acts_in_forward_runs_the_network_again(
    compose_cfg: Any, tiny_root: Path, tiny_ckpt: Path, tiny_overrides: list[str], tmp_path: Path
) -> None:
    """``static_without_past`` is applied to the logits in ``forward``
    (``Task.forward_decode_options``): re-decoding the first pass's outputs would score ``false``
    as ``true``."""
    args = (compose_cfg, tiny_root, tiny_ckpt, tiny_overrides)
    # cells as decoded: the tiny model's own answer in that window is moving only on ground
    # cells, which the ground rule would trim to static as well
    cells = "+decode.motion.ground_clearance=0"
    metrics, out = _eval(
        *args, tmp_path / "sweep", "+sweep.motion.static_without_past=[true,false]", cells
    )
    on, off = json.loads((out / "sweep.json").read_text())
    assert (on["value"], off["value"]) == (True, False)
    alone, _ = _eval(*args, tmp_path / "off", "+decode.motion.static_without_past=false", cells)
    for name, value in _figures(metrics).items():
        assert on["metrics"][name] == pytest.approx(value, abs=1e-6), name
    for name, value in _figures(alone).items():
        assert off["metrics"][name] == pytest.approx(value, abs=1e-6), name
    # the first window of the validation sequence repeats one scan: the model's own answer
    # there differs from "static", so the rows differ only if the network ran again
    assert on["metrics"]["bev_iou"] != off["metrics"]["bev_iou"]


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("+sweep.detection.score_threshold=[0.5]", r"sweep\.detection: the model has no task"),
        (
            "+sweep.motion.thresh=[0.5]",
            r"sweep\.motion\.thresh: MotionSegTask has no decode option",
        ),
        ("+sweep.motion.threshold=[0.5,1.5]", r"sweep\.motion\.threshold: .*must lie in \(0, 1\)"),
        ("+sweep.motion.threshold=0.5", r"sweep\.motion\.threshold: expected a non-empty list"),
        ("+sweep.motion.threshold=[]", r"sweep\.motion\.threshold: expected a non-empty list"),
        ("+sweep.motion=0.5", r"sweep: expected task -> \{option: \[values\]\}"),
    ],
)
def test_a_bad_sweep_is_refused_before_the_run(
    compose_cfg: Any,
    tiny_root: Path,
    tiny_ckpt: Path,
    tiny_overrides: list[str],
    tmp_path: Path,
    override: str,
    message: str,
) -> None:
    with pytest.raises(ConfigError, match=message):
        _eval(compose_cfg, tiny_root, tiny_ckpt, tiny_overrides, tmp_path, override)
    assert not (tmp_path / "metrics.json").exists()
