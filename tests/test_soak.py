"""Concurrency soak tests: processes that share an output folder or a sample cache.

1. Two ``bevmtl-eval`` processes started together on the same data, writing the same
   predictions and output folder: both succeed, every ``.label`` file is whole, ``metrics.json``
   parses, no temporary file is left.
2. Two processes, each with a ``num_workers=2`` DataLoader over 600 windows with the sample cache
   on (``data.cache=true``), sharing one cache folder at the same time: every sample equals a
   fresh, uncached computation, and the cache holds exactly one whole file per window.
3. A cached sample whose scan file changed afterwards is computed again, not served stale.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli_data_args, cli_env, temp_leftovers, write_sequence

from bevmtl.data.semantickitti import write_scan

pytestmark = pytest.mark.slow


def _wait_all(procs: list[subprocess.Popen[str]], timeout: float) -> list[tuple[int, str, str]]:
    """``(exit code, stdout, stderr)`` of every process; kills them all past ``timeout``."""
    deadline = time.monotonic() + timeout
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            results.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return results


def test_two_evals_share_one_output_folder(tmp_path: Path, tiny_lightning_ckpt: Path) -> None:
    root = tmp_path / "data"
    write_sequence(root, "00", num_scans=5, num_points=500, seed=0)
    write_sequence(root, "01", num_scans=80, num_points=2000, seed=1)  # 80 prediction files
    args = [*cli_data_args(root), f"ckpt_path={tiny_lightning_ckpt}", "hydra.run.dir=out"]
    cmd = [sys.executable, "-m", "bevmtl.cli.eval", *args]
    env = cli_env(OMP_NUM_THREADS="1")
    procs = [
        subprocess.Popen(
            cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    for code, _, err in _wait_all(procs, timeout=240):
        assert code == 0, err[-3000:]

    out = tmp_path / "out"
    scans = sorted((root / "sequences" / "01" / "velodyne").glob("*.bin"))
    preds = out / "predictions" / "sequences" / "01" / "predictions"
    assert sorted(p.stem for p in preds.glob("*.label")) == [p.stem for p in scans]
    for scan in scans:
        label = preds / f"{scan.stem}.label"
        assert label.stat().st_size == 4 * (scan.stat().st_size // 16), label
        values = np.unique(np.fromfile(label, dtype=np.uint32))
        assert set(values.tolist()) <= {9, 251}, (label, values)
    metrics = json.loads((out / "metrics.json").read_text())
    assert "val/motion/bev_iou" in metrics
    assert (out / "metrics.md").read_text().startswith("| metric | value |")
    from PIL import Image

    for png in sorted((out / "plots").glob("*.png")):
        with Image.open(png) as image:
            image.verify()
    assert not temp_leftovers(tmp_path), temp_leftovers(tmp_path)


#: One process of the cache soak: a cached ``num_workers=2`` loader, twice over every window,
#: each sample compared with a fresh computation of the same window without a cache.
_CACHE_WORKER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from bevmtl.data.datamodule import BEVDataModule
    from bevmtl.geometry import BEVGrid

    root, cache_dir, report = sys.argv[1:4]

    def module(cache):
        return BEVDataModule(
            root,
            splits={"train": ["00", "01"], "val": ["00", "01"]},
            grid=BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), resolution=0.2),
            min_moving_points=0,
            batch_size=4,
            num_workers=2 if cache else 0,
            cache=cache,
            cache_dir=cache_dir if cache else None,
        )

    cached = module(True)
    cached.setup("validate")
    fresh = module(False).dataset("val")
    loader = cached.val_dataloader()
    seen = mismatches = 0
    bad = []
    for epoch in range(2):
        i = 0
        for batch in loader:
            for b, meta in enumerate(batch["meta"]):
                want = fresh[i]
                same = (
                    meta == want["meta"]
                    and np.array_equal(batch["bev"][b].numpy(), want["bev"].numpy())
                    and np.array_equal(batch["point_cells"][b].numpy(), want["point_cells"].numpy())
                    and np.array_equal(batch["motion"][b].numpy(), want["motion"].numpy())
                )
                if not same:
                    mismatches += 1
                    bad.append([epoch, i, meta["sequence"], meta["frame"]])
                i += 1
                seen += 1
        assert i == len(fresh), (i, len(fresh))
    json.dump({"seen": seen, "windows": len(fresh), "mismatches": mismatches, "bad": bad[:10]},
              open(report, "w"))
    """
)


def _cache_root(tmp: Path) -> Path:
    root = tmp / "data"
    for name, seed in (("00", 0), ("01", 1)):
        write_sequence(root, name, num_scans=300, num_points=300, seed=seed)
    return root


def test_two_processes_share_a_sample_cache(tmp_path: Path) -> None:
    root = _cache_root(tmp_path)  # 600 windows
    cache = tmp_path / "cache"
    script = tmp_path / "cache_worker.py"
    script.write_text(_CACHE_WORKER)
    env = cli_env(OMP_NUM_THREADS="1")
    start = time.monotonic()
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(root), str(cache), str(tmp_path / f"report{k}.json")],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in range(2)
    ]
    for code, _, err in _wait_all(procs, timeout=150):
        assert code == 0, err[-3000:]
    assert time.monotonic() - start < 150
    for k in range(2):
        report = json.loads((tmp_path / f"report{k}.json").read_text())
        assert report["windows"] == 600 and report["seen"] == 1200, report
        assert report["mismatches"] == 0, report
    files = sorted(cache.rglob("*.npz"))
    assert len(files) == 600, len(files)  # one per window, nothing else
    for f in files[::37]:
        with np.load(f) as z:
            assert {"bev", "point_cells", "padded"} <= set(z.files)
    assert not temp_leftovers(tmp_path), temp_leftovers(tmp_path)


def test_cache_is_not_stale_after_a_scan_changes(tmp_path: Path) -> None:
    from bevmtl.data.datamodule import BEVDataModule
    from bevmtl.geometry import BEVGrid

    root = tmp_path / "data"
    for name, seed in (("00", 0), ("01", 1)):
        write_sequence(root, name, num_scans=6, num_points=300, seed=seed)

    def dataset(cache: bool) -> object:
        dm = BEVDataModule(
            str(root),
            splits={"train": ["00"], "val": ["01"]},
            grid=BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), resolution=0.2),
            min_moving_points=0,
            cache=cache,
            cache_dir=str(tmp_path / "cache") if cache else None,
        )
        return dm.dataset("val")

    warm = dataset(True)
    for i in range(len(warm)):  # type: ignore[arg-type]
        warm[i]  # type: ignore[index]
    scan = root / "sequences" / "01" / "velodyne" / "000003.bin"
    points = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    points[:, 0] = np.clip(points[:, 0] * 0.3, 0.5, None)  # same size, other cells
    time.sleep(0.01)
    write_scan(scan, points)
    cached, fresh = dataset(True), dataset(False)
    for i in (3, 4, 5):  # the windows that hold scan 3
        got, want = cached[i], fresh[i]  # type: ignore[index]
        same = np.array_equal(got["bev"].numpy(), want["bev"].numpy())
        assert same, f"window {i}: the cache served the bev of the scan before it changed"
