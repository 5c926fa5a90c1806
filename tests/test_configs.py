"""Every shipped config builds, not only composes: each option of each config group (conftest's
``group_case``, the cases ``tests/test_config_types.py`` type-checks) is composed with its
primary config, pointed at the tiny synthetic dataset, and instantiated: the data module (set
up, one window read, where its layout fits the tiny data), the grid, the augmentation, the
whole ``cfg.model`` with ``bevmtl.config.build`` (its tasks bound to the backbone) and one
forward pass on a zero batch of the configured shape, the optimizer and scheduler, the trainer,
callbacks and loggers, the export target and options, the sweeper's sampler.

What is not built, and why: the GPU trainers (``trainer=gpu``, ``ddp``) on a machine without
CUDA, where Lightning refuses ``accelerator="gpu"`` in the constructor (they are composed,
type-checked and that refusal asserted); Hydra's own nodes (the Optuna sweeper and the SLURM
launcher are Hydra plugins that Hydra instantiates itself with its own arguments: they are
composed and resolved; the sweeper's sampler, an ordinary ``_target_``, is built); the KITTI
object data module's data (the tiny dataset is in the SemanticKITTI layout: it is built and its
one-line layout error asserted).

Also here: the config layout itself (the grid group every data config uses, presets at most one
level deep, one copy of the export options, only registered resolvers).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from omegaconf import DictConfig, OmegaConf, open_dict

import bevmtl.conf
from bevmtl.config import build, check_config
from bevmtl.geometry import BEVGrid

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CONF = Path(bevmtl.conf.__file__).parent
PRIMARIES = ("train", "eval", "viz", "export")

#: The tiny grid the configs are built on (64 x 64 cells), as conftest's ``TINY_CLI_GRID``.
TINY_GRID = {"x_range": [0.0, 12.8], "y_range": [-6.4, 6.4], "resolution": 0.2}
TINY_SPLITS = {"train": ["00"], "val": ["01"], "test": ["01"]}
#: The grid files' cells (H, W).
GRID_SHAPES = {"paper": (480, 320), "small": (128, 96)}

ComposeConfig = Callable[..., DictConfig]


# ----------------------------------------------------------------------------- helpers


def _is_kitti_object(node: Any) -> bool:
    return str(node.get("_target_", "")).endswith("KITTIObjectDataModule")


def _data_nodes(data: DictConfig) -> list[DictConfig]:
    """The data-module nodes that read files: ``data`` itself, or a mixed module's sources."""
    return [data.sources[k] for k in data.sources] if "sources" in data else [data]


def _shrink(cfg: DictConfig, root: Path, cache: Path) -> None:
    """Point every data source at ``root`` (splits 00 / 01 / 01, caches under ``cache``, no
    frame filter) on the tiny grid, batch 2; the rest of the config stays as shipped."""
    with open_dict(cfg):
        for key, value in TINY_GRID.items():
            cfg.data.grid[key] = value  # the sources interpolate ${data.grid}
        cfg.data.batch_size = 2
        cfg.data.num_workers = 0
        for node in _data_nodes(cfg.data):
            node.root = str(root)
            node.cache_dir = str(cache)
            node.num_workers = 0
            if not _is_kitti_object(node):  # its splits are the layout's own
                node.splits = TINY_SPLITS
                node.min_moving_points = 0


def _input_shape(cfg: DictConfig) -> tuple[int, int, int, int]:
    """``(T, C, H, W)`` of one window as the data config describes it."""
    grid = build(cfg.data.grid)
    return (int(cfg.data.num_frames), len(cfg.data.channels), *grid.shape)


def _check_data(cfg: DictConfig, datamodule: Any, stage: str) -> None:
    """Set each data source up and read one window of the shape the config describes, where
    its layout fits the tiny data (SemanticKITTI); a KITTI object source: its layout error, one
    line (the tiny data has no ``training/velodyne``)."""
    from bevmtl.data.mixed import KITTIObjectDataModule
    from bevmtl.data.semantickitti import DataError

    sources = getattr(datamodule, "sources", {"data": datamodule})  # a mixed module's, or itself
    split = {"fit": "train", "test": "test", "validate": "val"}[stage]
    for name, source in sources.items():
        if isinstance(source, KITTIObjectDataModule):
            with pytest.raises(
                DataError, match=r"no training/velodyne \(KITTI object layout\)"
            ) as e:
                source.prepare_data()
            assert "\n" not in str(e.value), name
            continue
        source.prepare_data()
        source.setup(stage)
        dataset = source.datasets[split]
        assert len(dataset) > 0, name
        assert tuple(dataset[0]["bev"].shape) == _input_shape(cfg), name


def _check_model(cfg: DictConfig, model: Any) -> None:
    """One forward pass on a zero batch ``(B, T, C, H, W)``: every task answers, batch first,
    and dense outputs lie on the grid."""
    t, c, h, w = _input_shape(cfg)
    model.eval()
    with torch.no_grad():
        out = model({"bev": torch.zeros(2, t, c, h, w)})
    assert set(out) == set(cfg.tasks)
    for name, maps in out.items():
        assert maps, name
        for key, value in maps.items():
            assert value.shape[0] == 2 and torch.isfinite(value).all(), (name, key)
            if value.ndim == 4:
                assert tuple(value.shape[-2:]) == (h, w), (name, key, tuple(value.shape))
    if "motion" in out:
        assert tuple(out["motion"]["logits"].shape) == (2, 2, h, w)


def _built(group: Any) -> list[Any]:
    """Every ``_target_`` entry of a dict-of-configs group (callbacks, loggers), built."""
    if not group:
        return []
    return [build(n) for n in group.values() if n is not None and "_target_" in n]


def _check_trainer(cfg: DictConfig) -> None:
    import pytorch_lightning as pl

    loggers = _built(cfg.get("logger"))
    callbacks = _built(cfg.get("callbacks"))
    if not loggers:  # as bevmtl-train: nothing to report learning rates to
        callbacks = [c for c in callbacks if not isinstance(c, pl.callbacks.LearningRateMonitor)]
    kwargs = {"callbacks": callbacks, "logger": loggers or False}
    if cfg.trainer.accelerator == "gpu" and not torch.cuda.is_available():
        # Lightning refuses a GPU accelerator in the constructor where there is none: the
        # config is composed and type-checked, and the refusal is Lightning's, not the config's
        check_config(cfg.trainer, overrides=kwargs)
        with pytest.raises(Exception, match="No supported gpu backend found"):
            build(cfg.trainer, **kwargs)
        return
    trainer = build(cfg.trainer, **kwargs)
    assert isinstance(trainer, pl.Trainer)
    assert trainer.world_size == int(cfg.trainer.devices) * int(cfg.trainer.get("num_nodes", 1))


def _check_train(cfg: DictConfig) -> None:
    from bevmtl.cli.train import build_system

    datamodule, module = build_system(cfg)  # data, model (build(cfg.model)), module
    _check_model(cfg, module.model)
    configured = module.configure_optimizers()  # the optimizer and scheduler partials, called
    optimizer = configured["optimizer"] if isinstance(configured, dict) else configured
    assert isinstance(optimizer, torch.optim.Optimizer)
    assert (cfg.scheduler is None) == (not isinstance(configured, dict))
    _check_trainer(cfg)
    _check_data(cfg, datamodule, "fit")


# ----------------------------------------------------------------------------- every option


def test_every_config_builds(
    group_case: tuple[str, tuple[str, ...]],
    compose_cfg: ComposeConfig,
    tiny_root: Path,
    tmp_path: Path,
) -> None:
    primary, overrides = group_case
    shipped = compose_cfg(primary, overrides, tmp_path / "out")
    # the grid as shipped: a BEVGrid that the network's stride divides
    grid = build(shipped.data.grid)
    assert isinstance(grid, BEVGrid)
    grid.check_stride(int(shipped.data.get("stride", 32)))
    for name, shape in GRID_SHAPES.items():
        if f"grid={name}" in overrides:
            assert grid.shape == shape

    if any(o.startswith("hydra/launcher=") for o in overrides):
        # a Hydra plugin Hydra builds with its own arguments: composed and resolved only
        launcher = OmegaConf.to_container(shipped.hydra.launcher, resolve=True)
        assert isinstance(launcher, dict) and launcher["_target_"].endswith("Launcher")
        assert launcher["nodes"] == shipped.trainer.num_nodes
        return
    if any(o.startswith("hparams_search=") for o in overrides):
        sweeper = shipped.hydra.sweeper
        sampler = build(sweeper.sampler)  # the sweeper itself is Hydra's to build
        assert type(sampler).__name__ == sweeper.sampler._target_.rsplit(".", 1)[1]
        for key in sweeper.params:
            assert OmegaConf.select(shipped, key) is not None, f"searches {key}: not in train"

    cfg = compose_cfg(primary, overrides, tmp_path / "out")
    _shrink(cfg, tiny_root, tmp_path / "cache")
    if primary == "train":
        _check_train(cfg)
    elif primary == "export":
        from bevmtl.export.pipeline import ExportOptions
        from bevmtl.export.target import ExportTarget

        assert isinstance(build(cfg.export), ExportTarget)
        assert isinstance(build(cfg.options), ExportOptions)
        _check_data(cfg, build(cfg.data), "fit")  # calibration (train) and parity (val)
    else:  # eval, viz: data only (the model comes from the checkpoint)
        datamodule = build(cfg.data)
        _check_data(cfg, datamodule, "test" if primary == "eval" else "fit")


# ----------------------------------------------------------------------------- layout


def _defaults(path: Path) -> list[Any]:
    return list((yaml.safe_load(path.read_text()) or {}).get("defaults", []))


def _experiment_includes(path: Path) -> list[str]:
    """The other experiment files ``path``'s defaults list includes (not ``override /...``)."""
    out = []
    for entry in _defaults(path):
        name = entry if isinstance(entry, str) else None
        if (
            name is not None
            and name != "_self_"
            and (CONF / "experiment" / f"{name}.yaml").exists()
        ):
            out.append(name)
    return out


def test_presets_are_at_most_one_level_deep() -> None:
    for path in sorted((CONF / "experiment").glob("*.yaml")):
        included = _experiment_includes(path)
        assert len(included) <= 1, (path.name, included)
        for name in included:
            assert not _experiment_includes(CONF / "experiment" / f"{name}.yaml"), (path.name, name)
    assert _experiment_includes(CONF / "experiment" / "multitask.yaml") == []
    for path in (CONF / "experiment").glob("ablation_*.yaml"):
        assert _experiment_includes(path) == ["ablation"], path.name


def _grid_nodes(node: Any, key: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(node, dict):
        for k, v in node.items():
            sub = f"{key}.{k}" if key else str(k)
            if k == "grid":
                yield sub, v
            yield from _grid_nodes(v, sub)


def test_every_data_config_takes_the_grid_group(compose_cfg: ComposeConfig, tmp_path: Path) -> None:
    # no data config types a grid: data.grid is the grid group's, a mixed module's sources
    # interpolate it
    for path in sorted((CONF / "data").glob("*.yaml")):
        for key, value in _grid_nodes(yaml.safe_load(path.read_text())):
            assert value == "${data.grid}", f"{path.name}: {key} is {value!r}"
    for name in PRIMARIES:
        assert {"grid": "paper"} in _defaults(CONF / f"{name}.yaml"), name
    for path in (CONF / "grid").glob("*.yaml"):
        assert path.read_text().startswith("# @package data.grid\n"), path.name
    for data in sorted(p.stem for p in (CONF / "data").glob("*.yaml")):
        cfg = compose_cfg("train", [f"data={data}", "grid=small"], tmp_path)
        grids = [cfg.data.grid] + [cfg.data.sources[k].grid for k in cfg.data.get("sources", {})]
        assert all(build(g).shape == GRID_SHAPES["small"] for g in grids), data
    # single keys still override, and what reads the grid follows
    cfg = compose_cfg(
        "train", ["augment=cutpaste", "grid=small", "data.grid.x_range=[0,12.8]"], tmp_path
    )
    assert build(cfg.data.grid).shape == (64, 96)
    assert list(cfg.data.augment.transforms.cutpaste.x_range) == [0, 12.8]
    assert list(cfg.data.augment.transforms.cutpaste.y_range) == [-9.6, 9.6]
    # a preset's grid=small gives way to the command line's
    cfg = compose_cfg("train", ["experiment=quickstart", "grid=paper"], tmp_path)
    assert build(cfg.data.grid).shape == GRID_SHAPES["paper"]


def test_export_options_have_one_source(compose_cfg: ComposeConfig, tmp_path: Path) -> None:
    from bevmtl.export.pipeline import ExportOptions

    source = yaml.safe_load((CONF / "export_options" / "default.yaml").read_text())
    fields = {f.name for f in dataclasses.fields(ExportOptions)}
    assert set(source) - {"_target_"} == fields  # every option spelt out, one to one
    for path in [CONF / "export.yaml", *CONF.glob("callbacks/*.yaml"), *CONF.glob("export/*")]:
        typed = re.findall(
            r"^\s*(?:calibration_windows:|_target_: \S*ExportOptions)", path.read_text(), re.M
        )
        assert not typed, (path.name, typed)  # no second copy of the options
    cli = compose_cfg("export", ["ckpt_path=x"], tmp_path).options
    hook = compose_cfg("train", ["callbacks=export"], tmp_path).callbacks.export.options
    assert OmegaConf.to_container(cli) == OmegaConf.to_container(hook) == source
    assert build(cli) == build(hook) == ExportOptions(**{k: source[k] for k in fields})
    # the keys bevmtl-export and the callback are overridden by
    cli = compose_cfg("export", ["ckpt_path=x", "options.threads=1"], tmp_path).options
    assert build(cli).threads == 1
    hook = compose_cfg(
        "train", ["callbacks=export", "callbacks.export.options.threads=1"], tmp_path
    ).callbacks.export
    assert build(hook).options.threads == 1


def test_configs_use_only_registered_resolvers() -> None:
    used = set()
    for path in CONF.rglob("*.yaml"):
        used |= set(re.findall(r"\$\{([A-Za-z_][\w.]*):", path.read_text()))
    builtin = {"oc.select", "oc.env", "oc.create", "oc.decode", "oc.deprecated", "hydra", "now"}
    for name in used - builtin:
        assert OmegaConf.has_resolver(name), name
    for name in ("take", "not_null", "last_or"):  # gone with the widths the tasks now bind
        assert not OmegaConf.has_resolver(name), name
