"""Ablation presets, the multirun collector, the Optuna preset, DDP on 2 CPU processes, SLURM.

The multirun, Optuna and DDP tests start ``bevmtl-train`` in a subprocess (Lightning's DDP
relaunches the command once per extra rank, and a multirun owns the process); they are marked
slow.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
import yaml
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra

import bevmtl.conf
from bevmtl.cli.report import collect, format_csv, format_markdown
from bevmtl.cli.report import main as report_main
from bevmtl.config import register_resolvers

register_resolvers()

CONF = Path(bevmtl.conf.__file__).parent
TRAIN = [sys.executable, "-m", "bevmtl.cli.train"]
ROWS = [
    "ablation_single_mul",
    "ablation_single_sub",
    "ablation_single_semantics",
    "ablation_multi_no_joint",
    "ablation_limoseg",
]


def _names(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def _run(cmd: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


def test_every_ablation_row_exists_and_differs_as_in_table_2(
    tmp_path: Path, compose_cfg: Any
) -> None:
    assert [n for n in _names("experiment") if n.startswith("ablation_")] == sorted(ROWS)
    heads = {}
    for row in ROWS:
        cfg = compose_cfg("train", [f"experiment={row}", "data.root=unused"], tmp_path)
        assert cfg.label, row
        head = cfg.tasks.motion.head
        heads[row] = (head.single_encoder, head.residual, head.joint_features, head.in_channels)
        assert cfg.trainer.max_steps == 400 and cfg.module.scheduler_interval == "step"
    assert heads["ablation_single_mul"] == (True, "mul", True, 3)
    assert heads["ablation_single_sub"] == (True, "sub", True, 3)
    assert heads["ablation_single_semantics"] == (True, "mul", True, 6)
    assert heads["ablation_multi_no_joint"] == (False, "mul", False, 3)
    assert heads["ablation_limoseg"] == (False, "mul", True, 3)


@pytest.mark.parametrize("name", _names("hparams_search"))
def test_every_hparams_search_config_composes(name: str, tmp_path: Path) -> None:
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose("train", [f"hparams_search={name}"], return_hydra_config=True)
    assert "optuna" in cfg.hydra.sweeper._target_.lower()
    assert cfg.hydra.sweeper.params
    for key in cfg.hydra.sweeper.params:
        assert key.split(".")[0] in cfg, f"{name}: searches {key}, not in the train config"


@pytest.mark.parametrize("trainer", _names("trainer"))
def test_every_trainer_preset_composes(trainer: str, tmp_path: Path, compose_cfg: Any) -> None:
    cfg = compose_cfg("train", [f"trainer={trainer}", "data.root=unused"], tmp_path)
    assert cfg.trainer._target_ == "pytorch_lightning.Trainer"
    if trainer.startswith("ddp"):
        assert cfg.trainer.num_nodes == 1 and cfg.trainer.use_distributed_sampler


def test_slurm_launcher_composes() -> None:
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose(
            "train",
            ["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4", "trainer.num_nodes=2"],
            return_hydra_config=True,
        )
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    # one task per GPU, so that Lightning takes the ranks from SLURM and relaunches nothing
    assert launcher.tasks_per_node == launcher.gpus_per_node == 4 and launcher.nodes == 2


# ----------------------------------------------------------------------------- collector


def _fake_run(root: Path, job: int, config: dict[str, object], metrics: dict | None) -> Path:
    run = root / str(job)
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"job={job}"]))
    if metrics is not None:
        (run / "metrics.json").write_text(json.dumps(metrics))
    return run


def test_collector_table_with_a_failed_run(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    base = {
        "seed": 1,
        "paths": {"output_dir": "x"},
        "tasks": {"motion": {"head": {"residual": "mul"}}},
    }
    _fake_run(
        tmp_path, 0, {**base, "label": "mul"}, {"val/motion/bev_iou": 0.5, "best_model_score": 0.6}
    )
    sub = {**base, "label": "sub", "tasks": {"motion": {"head": {"residual": "sub"}}}}
    _fake_run(tmp_path, 1, sub, {"val/motion/bev_iou": 0.25, "best_model_score": 0.3})
    broken = {**base, "seed": 2, "paths": {"output_dir": "y"}}
    run = _fake_run(tmp_path, 2, broken, None)
    (run / "train.log").write_text("starting\nValueError: data.root=nowhere: no 'sequences'\n")
    (tmp_path / "10").mkdir()  # a folder that is not a run is left out

    runs = collect(tmp_path)
    assert [r.job for r in runs] == [0, 1, 2]
    assert [r.status for r in runs] == ["ok", "ok", "failed"]
    assert "no 'sequences'" in runs[2].error
    # what differs between the runs, and only that (paths are ignored)
    assert runs[0].difference == {"tasks.motion.head.residual": "mul", "seed": 1}
    assert runs[2].difference == {"tasks.motion.head.residual": "mul", "seed": 2}
    md = format_markdown(runs)
    lines = md.strip().splitlines()
    assert len(lines) == 2 + 3
    assert lines[0].startswith("| job | run | status | config difference | best_model_score")
    assert "| 1 | sub | ok |" in lines[3] and "0.3000" in lines[3] and "0.2500" in lines[3]
    assert "failed: ValueError" in lines[4]
    rows = format_csv(runs).strip().splitlines()
    assert len(rows) == 4 and rows[3].startswith("2,job=2,failed,")

    assert report_main([str(tmp_path)]) == 0
    assert (tmp_path / "results.md").read_text() == md
    assert "3 runs, 1 failed" in capsys.readouterr().out


def test_collector_rejects_a_folder_without_runs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no runs"):
        collect(tmp_path)


# ----------------------------------------------------------------------------- subprocesses


def _tiny(root: Path, tiny: Sequence[str]) -> list[str]:
    # every validation batch (the DDP comparison needs the whole split) and no loggers
    return [
        f"data.root={root}",
        *[o for o in tiny if not o.startswith("trainer.limit_val")],
        "trainer.limit_val_batches=null",
        "trainer.check_val_every_n_epoch=1",
        "trainer.val_check_interval=null",
        "callbacks.progress_bar=null",
        "logger=none",
        "callbacks.bev_images=null",
        "test_after_fit=false",
    ]


@pytest.mark.slow
def test_multirun_of_two_presets_gives_a_two_row_table(
    tiny_root: Path, tmp_path: Path, tiny_overrides: list[str]
) -> None:
    sweep = tmp_path / "sweep"
    done = _run(
        [
            *TRAIN,
            "-m",
            "experiment=ablation_single_mul,ablation_single_sub",
            *_tiny(tiny_root, tiny_overrides),
            f"hydra.sweep.dir={sweep}",
        ],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    runs = collect(sweep)
    assert [r.status for r in runs] == ["ok", "ok"]
    assert [r.label for r in runs] == [
        "single encoder + multiplication",
        "single encoder + subtraction",
    ]
    assert runs[0].difference["tasks.motion.head.residual"] == "mul"
    assert runs[1].difference["tasks.motion.head.residual"] == "sub"
    for r in runs:
        assert 0.0 <= r.metrics["val/motion/bev_iou"] <= 1.0
        assert Path(r.metrics["best_model_path"]).exists()
    assert len(format_markdown(runs).strip().splitlines()) == 4


@pytest.mark.slow
def test_optuna_search_returns_the_metric(
    tiny_root: Path, tmp_path: Path, tiny_overrides: list[str]
) -> None:
    sweep = tmp_path / "optuna"
    done = _run(
        [
            *TRAIN,
            "hparams_search=optuna",
            "hydra.sweeper.n_trials=2",
            "hydra.sweeper.sampler.n_startup_trials=2",
            *_tiny(tiny_root, tiny_overrides),
            f"hydra.sweep.dir={sweep}",
        ],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = yaml.safe_load((sweep / "optimization_results.yaml").read_text())
    best = result["best_value"]
    scores = [r.metrics["best_model_score"] for r in collect(sweep)]
    assert len(scores) == 2 and best == pytest.approx(max(scores))


@pytest.mark.slow
def test_ddp_on_two_cpu_processes_matches_one_process(
    tiny_root: Path, tmp_path: Path, compose_cfg: Any, tiny_overrides: list[str]
) -> None:
    """Validation metrics of a 2-process run equal a 1-process evaluation of the same weights.

    Each rank validates half of the split (DistributedSampler, 6 windows: no padding) and
    torchmetrics sums the confusion counts across ranks, so the IoUs must agree to float
    rounding (tolerance 1e-6).
    """
    from bevmtl.cli.eval import evaluate

    out = tmp_path / "ddp"
    done = _run(
        [*TRAIN, "trainer=ddp_cpu", *_tiny(tiny_root, tiny_overrides), f"hydra.run.dir={out}"],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    ckpt = out / "checkpoints" / "last.ckpt"
    assert ckpt.exists()
    ev = compose_cfg(
        "eval",
        [f"data.root={tiny_root}", *tiny_overrides[:6], f"ckpt_path={ckpt}", "split=val"],
        tmp_path / "ev",
    )
    single = evaluate(ev)
    for name in ("bev_iou", "bev_iou_skip_empty", "point_iou", "point_iou_in_grid"):
        key = f"val/motion/{name}"
        assert metrics[key] == pytest.approx(single[key], abs=1e-6), key
