"""``bevmtl-bench multitask``: the multi-task model against each of its tasks alone, for any
set of tasks (a task config found on Hydra's search path included)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from conftest import TINY_TRAIN

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _plugin_conf(folder: Path) -> Path:
    """A config folder with ``task/moving_cells.yaml``: a third task, as a plugin package would
    put it on Hydra's search path (here the motion task's class under another name)."""
    import bevmtl.conf

    motion = (Path(bevmtl.conf.__file__).parent / "task" / "motion.yaml").read_text()
    assert "# @package tasks.motion\n" in motion
    task = folder / "task"
    task.mkdir(parents=True)
    (task / "moving_cells.yaml").write_text(
        motion.replace("# @package tasks.motion\n", "# @package tasks.moving_cells\n")
    )
    return folder


def test_multitask_bench_rows_per_task(tiny_root: Path, tmp_path: Path, capsys: Any) -> None:
    from bevmtl.cli.bench import main

    conf = _plugin_conf(tmp_path / "plugin_conf")
    overrides = [
        f"hydra.searchpath=[file://{conf}]",
        "task=[detection,motion,moving_cells]",
        f"data.root={tiny_root}",
        *TINY_TRAIN[:6],
        "backbone.widths=[8,8,16,16,16]",
        "tasks.detection.head.hidden_channels=8",
        "tasks.moving_cells.head.encoder_widths=[8,8,16]",
        "tasks.moving_cells.head.joint_widths=[8,8,8,8]",
        # alone, the motion head takes the widths it gets from the backbone in the multi-task
        # model (its config says null: the backbone's enc1..enc3)
        "+bench.alone.tasks.motion.head.encoder_widths=[8,8,16]",
    ]
    assert main(["multitask", "--repeat", "1", *overrides]) == 0
    out = capsys.readouterr().out
    names = ("detection alone", "motion alone", "moving_cells alone", "multi-task")
    table = {}
    for line in out.splitlines():
        for name in names:
            fields = line[len(name) + 2 :].split()
            if line.startswith(f"  {name} ") and len(fields) == 4:  # parameters GMAC ms p90
                table[name] = (int(fields[0].replace(",", "")), float(fields[1]), float(fields[2]))
    assert list(table) == list(names), out
    alone = [table[n] for n in names[:3]]
    # the shared backbone: fewer parameters and MACs than the three models run separately
    assert table["multi-task"][0] < sum(r[0] for r in alone)
    assert table["multi-task"][1] < sum(r[1] for r in alone)
    assert "detection alone: with the backbone (without it: ValueError" in out
    assert "motion alone: without the backbone" in out
    assert "moving_cells alone: without the backbone" in out
    assert "multi-task / sum of single-task (detection + motion + moving_cells):" in out
