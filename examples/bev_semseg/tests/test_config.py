"""The installed plugin: Hydra finds its configs, they build, checkpoints trust its classes."""

from __future__ import annotations

from importlib.metadata import entry_points
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from bev_semseg.head import BEVSemSegHead
from bev_semseg.task import BEVSemSegTask

pytestmark = pytest.mark.usefixtures("one_torch_thread")

THREE = ["backbone=bevdetnet", "task=[detection,motion,bev_semseg]"]
#: a 64 x 32 grid at 0.2 m
_WIDE_GRID = [
    "data.grid.x_range=[0.0,12.8]",
    "data.grid.y_range=[-3.2,3.2]",
    "data.grid.resolution=0.2",
]


def test_installed_with_entry_points_and_search_path_plugin() -> None:
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    found = {ep.name: ep.value for ep in entry_points(group="bevmtl.trusted_targets")}
    assert found.get("bev_semseg_task") == "bev_semseg.task:BEVSemSegTask"
    assert found.get("bev_semseg_head") == "bev_semseg.head:BEVSemSegHead"
    names = [p.__name__ for p in Plugins.instance().discover(SearchPathPlugin)]
    assert "BEVSemSegSearchPathPlugin" in names


def test_task_config_composes_and_instantiates(compose_train) -> None:
    from bevmtl.config import build
    from bevmtl.models.multitask import MultiTaskModel

    cfg = compose_train(
        [*THREE, "backbone.widths=[8,8,16,16,16]", "backbone.stem_channels=8", *_WIDE_GRID]
    )
    assert list(cfg.tasks) == ["detection", "motion", "bev_semseg"]
    node = cfg.tasks.bev_semseg
    assert node._target_ == "bev_semseg.task.BEVSemSegTask"
    assert node.head._partial_ is True
    model = build(cfg.model)
    assert isinstance(model, MultiTaskModel)
    task = model.tasks["bev_semseg"]
    assert isinstance(task, BEVSemSegTask) and isinstance(task.head, BEVSemSegHead)
    assert task.head.in_channels == model.backbone.out_channels["out"] == 8
    assert task.head.num_classes == len(node.classes) == 7
    assert task.head.hidden_channels == node.head.hidden_channels
    # the whole model runs on the composed grid (H != W)
    h, w = build(cfg.data.grid).shape
    assert (h, w) == (64, 32)
    t, c = cfg.data.num_frames, len(cfg.data.channels)
    with torch.no_grad():
        out = model.eval()({"bev": torch.rand(1, t, c, h, w)})
    assert out["bev_semseg"]["logits"].shape == (1, 7, h, w)


def test_overrides_reach_the_task(compose_train) -> None:
    from bevmtl.config import build

    cfg = compose_train(
        [
            *THREE,
            "tasks.bev_semseg.classes=[vehicle,road]",
            "tasks.bev_semseg.class_weights=[2.0,1.0]",
            "tasks.bev_semseg.head.hidden_channels=5",
        ]
    )
    task = build(cfg.model).tasks["bev_semseg"]
    assert task.classes == ("vehicle", "road")
    assert task.class_weights.tolist() == [2.0, 1.0]
    assert (task.head.num_classes, task.head.hidden_channels) == (2, 5)


def test_a_typo_is_a_config_error(compose_train) -> None:
    from bevmtl.config import build
    from bevmtl.errors import ConfigError

    cfg = compose_train([*THREE, "+tasks.bev_semseg.clases=[road]"])
    with pytest.raises(ConfigError, match="clases"):
        build(cfg.model)


def test_without_a_backbone_the_error_says_which(compose_train) -> None:
    from bevmtl.config import build

    cfg = compose_train(["task=[motion,bev_semseg]"])
    with pytest.raises(Exception, match="backbone=bevdetnet"):
        build(cfg.model)


def test_three_tasks_experiment_matches_multitask(compose_train) -> None:
    three = compose_train(["experiment=three_tasks"])
    multi = compose_train(["experiment=multitask"])
    assert list(three.tasks) == ["detection", "motion", "bev_semseg"]
    keys = ("data", "backbone", "tasks.motion", "tasks.detection", "trainer", "optimizer")
    for key in (*keys, "scheduler", "callbacks", "optimized_metric"):
        a, b = OmegaConf.select(three, key), OmegaConf.select(multi, key)
        if OmegaConf.is_config(a):
            a, b = OmegaConf.to_container(a, resolve=True), OmegaConf.to_container(b, resolve=True)
        assert a == b, key
    weights = dict(three.module.task_weights)
    assert weights == {**dict(multi.module.task_weights), "bev_semseg": 1.0}
    assert three.task_name == "three_tasks"


def test_experiment_three_tasks_builds_the_training_system(compose_train) -> None:
    from bevmtl.config import build

    cfg = compose_train(["experiment=three_tasks"])
    model = build(cfg.model)
    assert set(model.tasks) == {"detection", "motion", "bev_semseg"}


# ---------------------------------------------------------------------------- checkpoints


def _model_config(compose_train) -> dict:
    from bevmtl.config import to_plain

    cfg = compose_train(
        [*THREE, "backbone.widths=[4,4,8,8,8]", "backbone.stem_channels=4", *_TINY_GRID]
    )
    return to_plain(cfg)


_TINY_GRID = [
    "data.grid.x_range=[0.0,12.8]",
    "data.grid.y_range=[-6.4,6.4]",
    "data.grid.resolution=0.2",
]


def test_check_targets_trusts_the_plugin_only_through_its_entry_points(
    compose_train, monkeypatch: pytest.MonkeyPatch
) -> None:
    import bevmtl.checkpoint as ckpt

    model_cfg = _model_config(compose_train)["model"]
    found = ckpt.check_targets(model_cfg, "ckpt_path=crafted.ckpt")
    assert "bev_semseg.task.BEVSemSegTask" in found
    assert "bev_semseg.head.BEVSemSegHead" in found
    # without the entry points the same config is refused, naming the plugin's target
    monkeypatch.setattr(ckpt, "plugin_targets", lambda: frozenset())
    with pytest.raises(ckpt.CheckpointError, match=r"bev_semseg\.(task|head)\."):
        ckpt.check_targets(model_cfg, "ckpt_path=crafted.ckpt")


def test_entry_points_trust_exact_names_only(compose_train) -> None:
    import bevmtl.checkpoint as ckpt

    model_cfg = _model_config(compose_train)["model"]
    model_cfg["tasks"]["bev_semseg"]["head"]["_target_"] = "bev_semseg.fields.learning_table"
    with pytest.raises(ckpt.CheckpointError, match=r"bev_semseg\.fields\.learning_table"):
        ckpt.check_targets(model_cfg, "ckpt_path=crafted.ckpt")


def test_a_crafted_checkpoint_loads(compose_train, tmp_path: Path) -> None:
    """A checkpoint file naming the plugin's classes rebuilds through ``load_model``."""
    from bevmtl.checkpoint import load_model
    from bevmtl.config import build

    config = _model_config(compose_train)
    torch.manual_seed(0)
    model = build(config["model"])
    state = {f"model.{k}": v for k, v in model.state_dict().items()}
    path = tmp_path / "crafted.ckpt"
    torch.save({"state_dict": state, "hyper_parameters": {"config": config}}, path)
    loaded, stored = load_model(path)
    assert isinstance(loaded.tasks["bev_semseg"], BEVSemSegTask)
    assert stored["tasks"]["bev_semseg"]["classes"] == list(loaded.tasks["bev_semseg"].classes)
    batch = {"bev": torch.rand(1, 3, 3, 64, 64)}
    model.eval()
    with torch.no_grad():
        a = model(batch)["bev_semseg"]["logits"]
        b = loaded(batch)["bev_semseg"]["logits"]
    assert torch.equal(a, b)
