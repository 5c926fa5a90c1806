"""A resumed run is the same run: kill -9 a training process in epoch 2, resume it from
``last.ckpt``, and the final weights, optimizer and BatchNorm statistics equal those of an
uninterrupted run bit for bit. Checkpoints are written atomically."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

#: a tiny, shuffled, augmented run: 6 training windows in batches of 1, 3 epochs
RUN = [
    "data.splits={train:['00'],val:['01'],test:['01']}",
    "data.grid.x_range=[0.0,12.8]",
    "data.grid.y_range=[-6.4,6.4]",
    "data.grid.resolution=0.2",
    "data.min_moving_points=0",
    "data.batch_size=1",
    "data.num_workers=0",
    "augment=standard",
    "tasks.motion.head.encoder_widths=[8,8,16]",
    "tasks.motion.head.joint_widths=[16,16,16,16]",
    "trainer.max_epochs=3",
    "trainer.limit_val_batches=2",
    "trainer.enable_progress_bar=false",
    "test_after_fit=false",
    "logger=none",
    "seed=5",
]


def _command(root: Path, out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "bevmtl.cli.train",
        f"data.root={root}",
        *RUN,
        f"paths.output_dir={out}",
        f"hydra.run.dir={out}",
        *extra,
    ]


def _state(path: Path) -> dict[str, torch.Tensor]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    flat = dict(ckpt["state_dict"])
    for i, opt in enumerate(ckpt["optimizer_states"]):
        for p, st in opt["state"].items():
            for k, v in st.items():
                if isinstance(v, torch.Tensor):
                    flat[f"optimizer{i}.{p}.{k}"] = v
    return flat


def _kill_after_epoch(cmd: list[str], last: Path, epochs_done: int, timeout: float) -> int:
    """Start ``cmd``, SIGKILL it once ``last`` has been replaced ``epochs_done`` times (an
    atomic save changes its inode), i.e. right after that epoch's save; returns its epoch."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen: set[int] = set()
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            with contextlib.suppress(FileNotFoundError):
                seen.add(last.stat().st_ino)
            if len(seen) >= epochs_done:
                break
            time.sleep(0.002)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    return int(torch.load(last, map_location="cpu", weights_only=True)["epoch"])


@pytest.mark.slow
def test_killed_and_resumed_run_equals_uninterrupted_run(tiny_root: Path, tmp_path: Path) -> None:
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    subprocess.run(_command(tiny_root, whole), check=True, capture_output=True, timeout=600)
    last = killed / "checkpoints" / "last.ckpt"
    epoch = _kill_after_epoch(_command(tiny_root, killed), last, epochs_done=2, timeout=600)
    assert epoch == 1  # killed in epoch 2, after epoch 1's checkpoint
    # a kill right after a save leaves whole checkpoints only (a kill mid-save: the old one and a
    # hidden temporary, which the resumed run's first save removes)
    for p in last.parent.glob("*.ckpt"):
        torch.load(p, map_location="cpu", weights_only=True)
    resume = subprocess.run(
        _command(tiny_root, killed, f"ckpt_path={last}"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert resume.returncode == 0, resume.stderr[-2000:]
    a, b = _state(whole / "checkpoints" / "last.ckpt"), _state(last)
    assert a.keys() == b.keys()
    differ = [k for k in a if not torch.equal(a[k], b[k])]
    assert not differ, f"{len(differ)} of {len(a)} tensors differ, first {differ[:3]}"
    assert not list(last.parent.glob(".*.tmp"))  # the resumed run's saves cleaned up


def test_atomic_checkpoint_io_keeps_the_old_file_and_cleans_orphans(tmp_path: Path) -> None:
    from bevmtl.training import _HOST, AtomicCheckpointIO

    io = AtomicCheckpointIO()
    target = tmp_path / "ckpts" / "last.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}, "epoch": 0}, target)
    before = target.read_bytes()

    class Boom:
        def __reduce__(self) -> tuple[object, ...]:
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        io.save_checkpoint({"state_dict": {}, "bad": Boom()}, target)
    assert target.read_bytes() == before  # the old checkpoint is intact
    assert not list(target.parent.glob(".*.tmp"))
    # a temporary file of a killed process (a pid that no longer exists) goes with the next save
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    orphan = target.parent / f".last.ckpt.{_HOST}.{dead.pid}.tmp"
    orphan.write_bytes(b"half a checkpoint")
    io.save_checkpoint({"state_dict": {"w": torch.zeros(3)}, "epoch": 1}, target)
    assert not orphan.exists()
    loaded = io.load_checkpoint(target)
    assert loaded["epoch"] == 1 and torch.equal(loaded["state_dict"]["w"], torch.zeros(3))


def test_checkpoint_io_never_unpickles(tmp_path: Path) -> None:
    from bevmtl.training import AtomicCheckpointIO

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self) -> tuple[object, ...]:
            return (open, (str(marker), "w"))

    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "x": Payload()}, evil)
    with pytest.raises(Exception, match=r"[Ww]eights only"):
        AtomicCheckpointIO().load_checkpoint(evil, weights_only=False)
    assert not marker.exists()
