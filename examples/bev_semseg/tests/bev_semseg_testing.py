"""Constants and helpers of the bev_semseg plugin's tests (imported by ``conftest.py`` and the
tests; the tests folder is on ``sys.path`` under pytest's default import mode)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

#: The plugin's folder (examples/bev_semseg) and the repository root above it.
PLUGIN_DIR = Path(__file__).resolve().parents[1]
#: Real SemanticKITTI fixtures beside the repository (absent in a user's clone).
SHARED_DATA = PLUGIN_DIR.parents[2] / "shared" / "data"

#: A 64 x 64 grid at 0.2 m.
TINY_GRID = [
    "data.grid.x_range=[0.0,12.8]",
    "data.grid.y_range=[-6.4,6.4]",
    "data.grid.resolution=0.2",
]
#: Data overrides for the tiny synthetic root (add ``data.root=...``).
TINY_DATA = [
    "data.splits={train:['00'],val:['01'],test:['01']}",
    *TINY_GRID,
    "data.min_moving_points=0",
    "data.batch_size=2",
]
#: The three-task model with tiny widths.
TINY_MODEL = [
    "backbone=bevdetnet",
    "task=[detection,motion,bev_semseg]",
    "backbone.widths=[8,8,16,16,16]",
    "backbone.stem_channels=8",
    "tasks.motion.head.encoder_widths=null",
    "tasks.motion.head.joint_widths=[16,16,16,16]",
    "tasks.detection.head.hidden_channels=8",
    "tasks.bev_semseg.head.hidden_channels=8",
]
#: One epoch of two batches, no loggers.
TINY_TRAIN = [
    *TINY_DATA,
    *TINY_MODEL,
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=2",
    "logger=none",
]


def cli_env() -> dict[str, str]:
    """Environment of a CLI subprocess: one thread per op, full tracebacks on failure."""
    env = dict(os.environ)
    env.update(HYDRA_FULL_ERROR="1", BEVMTL_TRACEBACK="1", OMP_NUM_THREADS="2")
    return env


def run_cli(
    module: str, args: Sequence[str], cwd: Path, timeout: float = 600
) -> subprocess.CompletedProcess[str]:
    """``python -m bevmtl.cli.<module> args...`` in ``cwd``; the completed process."""
    return subprocess.run(
        [sys.executable, "-m", f"bevmtl.cli.{module}", *args],
        cwd=cwd,
        env=cli_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def failure(proc: subprocess.CompletedProcess[str]) -> str:
    """The tail of a failed CLI's output, for an assertion message."""
    out, err = proc.stdout[-3000:], proc.stderr[-5000:]
    return f"rc={proc.returncode}\n--- stdout\n{out}\n--- stderr\n{err}"
