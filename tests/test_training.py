"""The training system end to end on a tiny synthetic dataset, through Hydra's compose API."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from bevmtl.data.datamodule import BEVDataModule, collate_windows
from bevmtl.data.semantickitti import DataError, SemanticKITTISequence


def test_every_experiment_composes(tiny_root: Path, tmp_path: Path, compose_cfg: Any) -> None:
    import bevmtl.conf

    for p in sorted((Path(bevmtl.conf.__file__).parent / "experiment").glob("*.yaml")):
        cfg = compose_cfg("train", [f"experiment={p.stem}", f"data.root={tiny_root}"], tmp_path)
        assert cfg.model.tasks, p.name


def test_datamodule_samples_and_collate(tiny_root: Path, tiny_datamodule: Any) -> None:
    dm = tiny_datamodule(tiny_root)
    dm.setup("fit")
    sample = dm.datasets["train"][2]
    assert sample["bev"].shape == (3, 3, 64, 64)
    assert sample["motion"].dtype == torch.int64 and sample["motion"].shape == (64, 64)
    n = len(SemanticKITTISequence(tiny_root / "sequences" / "00").scan(2))
    assert sample["point_cells"].shape == (n,) and sample["point_motion"].shape == (n,)
    assert sample["meta"] == {
        "sequence": "00",
        "frame": 2,
        "padded": [False] * 3,
        "num_points": n,
        "num_raw_points": n,  # every point of the .bin is finite: no "point_kept" mask
    }
    unlabelled = {k: v for k, v in sample.items() if k not in ("motion", "point_motion")}
    batch = collate_windows([sample, unlabelled])
    assert batch["bev"].shape == (2, 3, 3, 64, 64)
    assert batch["has_motion"].tolist() == [True, False]
    assert (batch["motion"][1] == 255).all()
    assert len(batch["point_cells"]) == 2
    freqs = dm.class_frequencies()
    assert sum(freqs) == pytest.approx(1.0) and 0 < freqs[1] < 0.5


def test_frame_filter_and_bad_root(tiny_root: Path, tmp_path: Path) -> None:
    dm = BEVDataModule(
        str(tiny_root),
        splits={"train": ["00"], "val": ["01"]},
        test_split="val",
        min_moving_points=10**9,
    )
    with pytest.raises(DataError, match="min_moving_points"):
        dm.setup("fit")
    empty = BEVDataModule(str(tmp_path), splits={"train": ["00"], "val": ["00"]}, test_split="val")
    with pytest.raises(DataError, match="no 'sequences' folder"):
        empty.setup("fit")
    with pytest.raises(ValueError, match="num_frames"):
        BEVDataModule(str(tiny_root), num_frames=0)
    from bevmtl.geometry import BEVGrid, GridError

    with pytest.raises(GridError, match="stride 32"):
        BEVDataModule(str(tiny_root), grid=BEVGrid(x_range=(0, 10), resolution=0.1))


def test_fast_dev_run_through_hydra(tiny_root: Path, tmp_path: Path, train_cfg: Any) -> None:
    from bevmtl.cli.train import train

    cfg = train_cfg(tiny_root, tmp_path, "trainer.fast_dev_run=true")
    metrics = train(cfg)
    assert torch.isfinite(torch.tensor(metrics["train/loss_epoch"]))


def test_train_eval_resume_and_weights_only(
    tiny_root: Path, tmp_path: Path, train_cfg: Any, evaluate_tiny: Any
) -> None:
    from bevmtl.cli.train import train

    out = tmp_path / "run"
    full = (
        "test_after_fit=false",
        "trainer.limit_train_batches=null",
        "trainer.limit_val_batches=null",
    )
    metrics = train(train_cfg(tiny_root, out, *full, "trainer.max_epochs=4"))
    ckpt = out / "checkpoints" / "last.ckpt"
    assert ckpt.exists()
    raw = torch.load(ckpt, map_location="cpu", weights_only=True)  # no OmegaConf objects inside
    assert raw["hyper_parameters"]["config"]["data"]["num_frames"] == 3
    step = raw["global_step"]
    assert step == 4 * 3  # 6 training windows in batches of 2, 4 epochs

    # Evaluating the last checkpoint on the validation split reproduces the last epoch's figures
    # (the loss is continuous, so agreement to 1e-5 means the same weights, data and metric).
    scores = evaluate_tiny(tiny_root, ckpt, tmp_path / "eval")
    assert scores["val/motion/loss"] == pytest.approx(metrics["val/motion/loss"], rel=1e-5)
    assert scores["val/motion/bev_iou"] == pytest.approx(metrics["val/motion/bev_iou"], abs=1e-6)
    assert Path(metrics["best_model_path"]).exists()
    preds = sorted(
        (tmp_path / "eval" / "predictions" / "sequences" / "01" / "predictions").glob("*.label")
    )
    assert [p.stem for p in preds] == [f"{i:06d}" for i in range(6)]  # every window of seq 01
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())

    # resume continues from the checkpoint's step
    out2 = tmp_path / "resumed"
    train(train_cfg(tiny_root, out2, *full, "trainer.max_epochs=5", f"ckpt_path={ckpt}"))
    resumed = torch.load(out2 / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert resumed["global_step"] == step + 3  # one more epoch, not five
    assert resumed["epoch"] == 4


def test_eval_rejects_another_architecture(
    tiny_root: Path, tmp_path: Path, compose_cfg: Any, tiny_overrides: list[str]
) -> None:
    from bevmtl.checkpoint import CheckpointError
    from bevmtl.cli.eval import evaluate

    ckpt = tmp_path / "other.ckpt"
    torch.save(
        {
            "state_dict": {"model.x": torch.zeros(1)},
            "hyper_parameters": {"config": {"model": {"_target_": "torch.nn.Identity"}}},
        },
        ckpt,
    )
    ev = compose_cfg(
        "eval", [f"data.root={tiny_root}", *tiny_overrides[:6], f"ckpt_path={ckpt}"], tmp_path
    )
    with pytest.raises(CheckpointError, match="not an allowed target"):
        evaluate(ev)
    trusting = [f"data.root={tiny_root}", *tiny_overrides[:6], f"ckpt_path={ckpt}"]
    ev = compose_cfg("eval", [*trusting, "trusted_targets=[torch.nn.Identity]"], tmp_path)
    with pytest.raises(CheckpointError, match="do not fit"):
        evaluate(ev)
    ev = compose_cfg(
        "eval",
        [f"data.root={tiny_root}", *tiny_overrides[:6], f"ckpt_path={tmp_path / 'no.ckpt'}"],
        tmp_path,
    )
    with pytest.raises(CheckpointError, match="file not found"):
        evaluate(ev)


def test_unknown_task_and_experiment_names(tmp_path: Path, compose_cfg: Any) -> None:
    from hydra.errors import MissingConfigException

    with pytest.raises(MissingConfigException, match="task"):
        compose_cfg("train", ["task=[nosuchtask]"], tmp_path)
    with pytest.raises(MissingConfigException, match="experiment"):
        compose_cfg("train", ["experiment=nosuch"], tmp_path)


def test_limoseg_overfits_one_synthetic_batch(tiny_root: Path, tiny_datamodule: Any) -> None:
    """The real head and task learn one batch of real synthetic windows to IoU >= 0.95."""
    from bevmtl.heads import MotionSegHead
    from bevmtl.tasks import MotionSegTask

    torch.manual_seed(0)
    dm = tiny_datamodule(tiny_root)
    dm.setup("fit")
    ds = dm.datasets["train"]
    batch = collate_windows([ds[i] for i in (2, 3)])
    assert (batch["motion"] == 1).sum() > 0, "the fixture must contain moving cells"
    task = MotionSegTask(MotionSegHead(encoder_widths=(8, 8, 16), joint_widths=(16, 16, 16, 16)))
    task.set_class_frequencies(dm.class_frequencies())
    opt = torch.optim.AdamW(task.parameters(), lr=5e-3)
    targets = task.build_targets(batch)
    for _ in range(150):
        loss = sum(task.loss(task(None, batch), targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    task.eval()
    with torch.no_grad():
        task.update_metrics("val", task(None, batch), targets)
    assert float(task.metrics["val"]["bev_iou"].compute()) >= 0.95


def _main_job_overrides(root: Path) -> list[str]:
    """The main job's training overrides for the tiny data: one epoch of two batches."""
    return [
        f"data.root={root}",
        "data.splits={train:['00'],val:['01'],test:['01']}",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=2",
        "logger=none",
    ]


def test_main_job_trains_evaluates_and_draws(tiny_root: Path, tmp_path: Path) -> None:
    from matplotlib import image as mpimg

    from bevmtl.cli.main import run

    overrides = _main_job_overrides(tiny_root)
    result = run(tmp_path / "main", overrides, pictures=1)
    assert 0.0 <= result["metrics"]["val/motion/bev_iou"] <= 1.0
    assert (tmp_path / "main" / "metrics.md").read_text().startswith("| metric | value |")
    (picture,) = result["pictures"]
    img = mpimg.imread(picture)
    # frames, then the motion task's ground truth, prediction and errors: four panels of the
    # quickstart grid (128 x 96 cells at 0.2 m), enlarged 4x, with 8 px gaps
    assert img.shape[:2] == (4 * 128, 4 * 4 * 96 + 3 * 8)


def test_main_job_with_seeds_evaluates_the_ensemble_of_its_runs(
    tiny_root: Path, tmp_path: Path
) -> None:
    """``--seeds 0,1``: one whole training per seed (``OUT/seed_S``), then the evaluation of
    their ensemble in ``OUT``, whose figures are those of ``bevmtl-eval`` on both checkpoints."""
    from bevmtl.checkpoint import load_model
    from bevmtl.cli.main import run
    from bevmtl.models.ensemble import ModelEnsemble

    overrides = _main_job_overrides(tiny_root)
    result = run(tmp_path / "main", overrides, pictures=0, seeds=[0, 1])
    ckpts = result["checkpoint"].split(", ")
    assert [Path(c).parents[1].name for c in ckpts] == ["seed_0", "seed_1"]
    model, _ = load_model(ckpts)
    (first, _), (second, _) = load_model(ckpts[0]), load_model(ckpts[1])
    assert isinstance(model, ModelEnsemble)
    bev = torch.rand(1, 3, 5, 128, 96)  # the quickstart channels and grid (tiny data: 0.2 m)

    def probs(m: Any) -> torch.Tensor:
        with torch.no_grad():
            return m({"bev": bev})["motion"]["logits"].softmax(1)

    assert not torch.allclose(probs(first), probs(second))  # two seeds, two models
    torch.testing.assert_close(probs(model), (probs(first) + probs(second)) / 2)
    # the figures are bevmtl-eval's of both checkpoints, not of the first alone
    from bevmtl.cli.eval import eval_config, evaluate

    def scored(ckpt: Any, out: str) -> dict[str, float]:
        cfg = eval_config(
            ckpt,
            [
                f"paths.output_dir={tmp_path / out}",
                "split=val",
                "write_predictions=false",
                *overrides[:2],
            ],
        )
        return evaluate(cfg)

    both, first_alone = scored(ckpts, "both"), scored(ckpts[0], "first")
    loss = "val/motion/loss"
    assert result["metrics"][loss] == pytest.approx(both[loss])
    assert result["metrics"][loss] != pytest.approx(first_alone[loss])


def test_unseen_motion_is_ignored_in_the_chosen_splits_only(
    tiny_root: Path, tiny_datamodule: Any, tmp_path: Path
) -> None:
    """``unseen_motion_splits=[train]``: a training window whose every past frame repeats scan t
    keeps its static labels and has its moving ones ignored (255), cells and points; a window
    with a real past scan, and every validation window, keep theirs; the shared sample cache
    holds the labels as the files have them."""
    plain, unseen = tiny_datamodule(tiny_root), tiny_datamodule(tiny_root)
    for dm in (plain, unseen):
        dm.cache, dm.cache_dir = True, tmp_path / "cache"
    unseen.unseen_motion_splits = ("train",)
    unseen.setup("fit")  # first: it writes the cache
    plain.setup("fit")
    for split, position, changed in (("train", 0, True), ("train", 1, False), ("val", 0, False)):
        a, b = plain.datasets[split][position], unseen.datasets[split][position]
        assert a["meta"]["padded"] == [False, position == 0, True]
        for key in ("motion", "point_motion"):
            moving = a[key] == 1
            assert moving.any(), (split, position, key)  # the case says something
            if changed:
                assert (b[key][moving] == 255).all() and not (b[key] == 1).any()
                assert torch.equal(b[key][~moving], a[key][~moving])
            else:
                assert torch.equal(a[key], b[key])
    # dataset(split) (pictures, an export's evaluation) labels any split as bevmtl-eval does:
    # as the test stage, whichever stage trains or validates on it
    for key in ("motion", "point_motion"):
        assert torch.equal(unseen.dataset("train")[0][key], plain.datasets["train"][0][key])
    unseen.unseen_motion_splits = ("test",)
    for split in ("train", "val"):
        a, b = plain.dataset(split)[0], unseen.dataset(split)[0]
        moving = a["motion"] == 1
        assert (b["motion"][moving] == 255).all() and not (b["motion"] == 1).any()
    with pytest.raises(ValueError, match=r"data\.unseen_motion_splits"):
        BEVDataModule(str(tiny_root), unseen_motion_splits=["training"])


@pytest.mark.parametrize(
    ("data", "splits"),
    [("synthetic", ["val", "test"]), ("semantickitti", []), ("real_composite", [])],
)
def test_which_data_configs_ignore_unseen_motion(
    data: str, splits: list[str], compose_cfg: Any, tmp_path: Path
) -> None:
    """The synthetic default scores motion where its windows can show it (its first window of
    24 repeats one scan); SemanticKITTI scores every scan as semantic-kitti-api does, and the
    composite labels its warm-up movers itself. Instantiated: the module gets the value."""
    from hydra.utils import instantiate

    cfg = compose_cfg("train", [f"data={data}", "data.root=somewhere"], tmp_path)
    assert list(cfg.data.unseen_motion_splits) == splits
    if data != "real_composite":  # its factory reads ROOT/composite.json
        assert list(instantiate(cfg.data).unseen_motion_splits) == splits
