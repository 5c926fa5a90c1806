"""Ablation presets, the multirun collector, the Optuna preset, DDP on 2 CPU processes, SLURM.

The multirun, Optuna and DDP tests start ``bevmtl-train`` in a subprocess (Lightning's DDP
relaunches the command once per extra rank, and a multirun owns the process); they are marked
slow.
"""

from __future__ import annotations

import csv
import json
import math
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


def _fake_run(
    root: Path,
    job: int,
    config: dict[str, object],
    metrics: dict | None,
    overrides: list[str] | None = None,
) -> Path:
    """A Hydra run folder as ``bevmtl-train -m`` leaves it (``metrics=None``: a failed run)."""
    run = root / str(job)
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    (run / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides or [f"job={job}"]))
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


# ------------------------------------------------------------- bevmtl-report --aggregate


def _seed_sweep(root: Path) -> None:
    """Two Table 2 rows x three seeds; the third ``sub`` seed failed. Jobs interleave the rows."""
    iou = {("mul", 0): 0.5, ("mul", 1): 0.6, ("mul", 2): 0.7, ("sub", 0): 0.2, ("sub", 1): 0.4}
    job = 0
    for seed in (0, 1, 2):
        for residual in ("mul", "sub"):
            config = {
                "label": residual,
                "seed": seed,
                "paths": {"output_dir": f"out/{job}"},
                "tasks": {"motion": {"head": {"residual": residual}}},
            }
            value = iou.get((residual, seed))
            metrics = None if value is None else {"val/motion/bev_iou": value, "time/fit_s": 10}
            run = _fake_run(root, job, config, metrics, [f"seed={seed}", f"job={job}"])
            if metrics is None:
                (run / "train.log").write_text("RuntimeError: out of memory\n")
            job += 1


def test_aggregate_mean_std_and_failed_runs(tmp_path: Path) -> None:
    from bevmtl.cli.report import aggregate, collect

    _seed_sweep(tmp_path)
    runs = collect(tmp_path)
    groups = aggregate(runs, ["seed"])
    # one group per residual, in the order of their first run; seed is no longer a difference
    assert [g.label for g in groups] == ["mul", "sub"]
    assert [g.difference for g in groups] == [
        {"tasks.motion.head.residual": "mul"},
        {"tasks.motion.head.residual": "sub"},
    ]
    assert [[r.job for r in g.runs] for g in groups] == [[0, 2, 4], [1, 3, 5]]
    assert [(len(g.ok), len(g.runs)) for g in groups] == [(3, 3), (2, 3)]

    mul = groups[0].stats("val/motion/bev_iou")
    assert mul.n == 3
    assert mul.mean == pytest.approx(0.6)
    assert mul.std == pytest.approx(0.1)  # sqrt((0.01 + 0 + 0.01) / 2), ddof=1
    assert (mul.min, mul.max) == (pytest.approx(0.5), pytest.approx(0.7))
    # the failed seed is counted above but not in the statistics
    sub = groups[1].stats("val/motion/bev_iou")
    assert sub.n == 2 and sub.mean == pytest.approx(0.3)
    assert sub.std == pytest.approx(math.sqrt(0.02))  # (0.01 + 0.01) / 1
    assert groups[1].stats("time/fit_s").std == 0.0
    assert groups[1].stats("not/a/metric").n == 0


def test_aggregate_single_ok_run_and_remaining_keys(tmp_path: Path) -> None:
    from bevmtl.cli.report import aggregate, collect, format_group_markdown

    # seed x lr: aggregating over seed leaves lr as the difference; over both, one group
    for job, (lr, seed, value) in enumerate([(1, 0, 0.5), (2, 0, 0.25), (1, 1, 0.7)]):
        config = {"seed": seed, "optimizer": {"lr": lr}}  # no label: overrides name the run
        _fake_run(tmp_path, job, config, {"val/motion/bev_iou": value})
    runs = collect(tmp_path)
    by_seed = aggregate(runs, ["seed"])
    assert [g.difference for g in by_seed] == [{"optimizer.lr": 1}, {"optimizer.lr": 2}]
    assert [[r.job for r in g.runs] for g in by_seed] == [[0, 2], [1]]
    # a label made of the overrides loses the aggregated key's override
    assert [g.label for g in by_seed] == ["job=0", "job=1"]
    single = by_seed[1].stats("val/motion/bev_iou")
    assert single.n == 1 and single.mean == 0.25 and single.std is None
    md = format_group_markdown(by_seed).splitlines()
    assert md[0] == "| run | ok / runs | config difference | val/motion/bev_iou |"
    assert md[2] == "| job=0 | 2 / 2 | optimizer.lr=1 | 0.6000 ± 0.1414 |"
    assert md[3] == "| job=1 | 1 / 1 | optimizer.lr=2 | 0.2500 |"  # one run: just the value

    both = aggregate(runs, ["seed", "optimizer"])  # a subtree key covers the keys below it
    assert len(both) == 1 and both[0].difference == {} and len(both[0].runs) == 3


def test_aggregate_spread_has_the_means_decimals(tmp_path: Path) -> None:
    from bevmtl.cli.report import aggregate, collect, format_group_markdown

    # false positives per scan (counts above 1000) print whole, spread included: 1186 ± 27
    for job, (seed, fp) in enumerate([(0, 1165.0), (1, 1207.0), (2, 1186.0)]):
        _fake_run(tmp_path, job, {"seed": seed, "label": "row"}, {"real/fp_per_scan": fp})
    md = format_group_markdown(aggregate(collect(tmp_path), ["seed"])).splitlines()
    assert md[2] == "| row | 3 / 3 |  | 1186 ± 21 |"  # std of (-21, 21, 0): sqrt(882 / 2)


def test_aggregate_csv_columns(tmp_path: Path) -> None:
    from bevmtl.cli.report import aggregate, collect, format_group_csv

    _seed_sweep(tmp_path)
    groups = aggregate(collect(tmp_path), ["seed"])
    with_metric = format_group_csv(groups, ["val/motion/bev_iou"])
    rows = list(csv.DictReader(with_metric.splitlines()))
    assert list(rows[0]) == [
        "run",
        "ok",
        "runs",
        "config difference",
        "jobs",
        "failed jobs",
        "val/motion/bev_iou_mean",
        "val/motion/bev_iou_std",
        "val/motion/bev_iou_min",
        "val/motion/bev_iou_max",
        "val/motion/bev_iou_n",
    ]
    mul, sub = rows
    assert (mul["run"], mul["ok"], mul["runs"]) == ("mul", "3", "3")
    assert mul["config difference"] == "tasks.motion.head.residual=mul"
    assert float(mul["val/motion/bev_iou_mean"]) == pytest.approx(0.6)
    assert float(mul["val/motion/bev_iou_std"]) == pytest.approx(0.1)
    assert float(mul["val/motion/bev_iou_min"]) == 0.5
    assert float(mul["val/motion/bev_iou_max"]) == 0.7
    assert mul["val/motion/bev_iou_n"] == "3"
    assert (sub["ok"], sub["runs"], sub["jobs"], sub["failed jobs"]) == ("2", "3", "1;3;5", "5")
    assert sub["val/motion/bev_iou_n"] == "2"
    # by default the metrics that the runs have
    header = format_group_csv(groups).splitlines()[0]
    assert "val/motion/bev_iou_mean" in header and "time/fit_s_max" in header


def test_report_main_aggregate_writes_tables(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bevmtl.cli.report import main as report_main

    _seed_sweep(tmp_path)
    assert report_main([str(tmp_path), "--aggregate", "seed", "--name", "seeds"]) == 0
    out = capsys.readouterr().out
    md = (tmp_path / "seeds.md").read_text()
    assert md in out and "6 runs in 2 groups, 1 failed" in out
    lines = md.splitlines()
    assert len(lines) == 2 + 2
    assert lines[2].startswith("| mul | 3 / 3 | tasks.motion.head.residual=mul | 0.6000 ± 0.1000")
    assert lines[3].startswith("| sub | 2 / 3 | tasks.motion.head.residual=sub | 0.3000 ± 0.1414")
    assert (tmp_path / "seeds.csv").read_text().startswith("run,ok,runs,")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left


def test_aggregate_unknown_key_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from bevmtl.cli.report import ReportError, aggregate, collect
    from bevmtl.cli.report import main as report_main
    from bevmtl.errors import BEVMTLError

    _seed_sweep(tmp_path)
    with pytest.raises(ReportError, match=r"--aggregate sede: no run has .* seed") as info:
        aggregate(collect(tmp_path), ["sede"])
    assert isinstance(info.value, BEVMTLError) and isinstance(info.value, ValueError)
    assert "tasks.motion.head.residual" in str(info.value)  # the differing keys are listed

    monkeypatch.delenv("BEVMTL_TRACEBACK", raising=False)
    with pytest.raises(SystemExit) as exit_info:
        report_main([str(tmp_path), "--aggregate", "seed", "nope"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bevmtl-report: error: --aggregate nope: no run")
    assert not (tmp_path / "results.md").exists()  # nothing written
