"""Config values are held against the constructors they reach before Hydra calls them
(``bevmtl.config.check_config``, run by ``bevmtl.config.build``): a wrongly typed value or an
unknown key is a one-line ``ConfigError`` naming the full config key, not an AssertionError or
TypeError from deep inside Lightning, a DataLoader or AdamW. Every shipped config passes."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import pytest
import torch
from omegaconf import OmegaConf

import bevmtl.conf
from bevmtl.config import build, check_config
from bevmtl.errors import ConfigError
from bevmtl.geometry import BEVGrid

if TYPE_CHECKING:
    from collections import OrderedDict as OnlyWhileTypeChecking

CONF = Path(bevmtl.conf.__file__).parent


@pytest.fixture
def train_config(
    compose_cfg: Callable[..., Any], tiny_overrides: list[str], tmp_path: Path
) -> Callable[..., Any]:
    """``train_config(*overrides)``: the tiny training's config (no data is read)."""

    def make(*overrides: str) -> Any:
        return compose_cfg("train", ["data.root=unused", *tiny_overrides, *overrides], tmp_path)

    return make


# ----------------------------------------------------------------------------- composed configs


@pytest.mark.parametrize(
    ("override", "message"),
    [
        # the cosine scheduler's T_max copies it, and the module is built first
        ("trainer.max_epochs=abc", r"^trainer\.max_epochs \(as scheduler\.T_max\): expected int"),
        ("data.batch_size=abc", r"^data\.batch_size: expected int, got 'abc' \(str\)$"),
        ("optimizer.lr=fast", r"^optimizer\.lr: expected float or Tensor, got 'fast' \(str\)$"),
        ("data.grid.x_range=[0,far]", r"^data\.grid\.x_range\[1\]: expected float, got 'far'"),
        ("data.batch_size=2.5", r"^data\.batch_size: expected int, got 2\.5 \(float\)$"),
        ("data.num_workers=-1", r"^data\.num_workers must be an int >= 0, got -1$"),
        ("data.batch_size=0", r"^data\.batch_size must be an int >= 1, got 0$"),
        ("+optimizer.betas=[0.9,x]", r"^optimizer\.betas\[1\]: expected float or Tensor, got 'x'"),
        ("+optimizer.lrate=0.1", r"^optimizer\.lrate: torch\.optim\.AdamW has no argument "),
        ("tasks.motion.head.residual=div", r"^tasks\.motion\.head\.residual: expected one of"),
    ],
)
def test_wrong_overrides_name_the_key(
    train_config: Callable[..., Any], override: str, message: str
) -> None:
    from bevmtl.cli.train import build_system

    cfg = train_config(override)
    with pytest.raises(ConfigError, match=message) as err:
        build_system(cfg)
    assert "\n" not in str(err.value)


def test_trainer_overrides_name_the_key(train_config: Callable[..., Any]) -> None:
    from bevmtl.cli.train import build_system

    for override, message in [
        (
            "trainer.max_epochs=abc",
            r"^trainer\.max_epochs: expected int or None, got 'abc' \(str\)$",
        ),
        ("trainer.precision=17", r"^trainer\.precision: expected one of 64, 32, 16, .*, got 17"),
        ("trainer.devices=[0,a]", r"^trainer\.devices\[1\]: expected int, got 'a' \(str\)$"),
        ("+trainer.max_epoch=3", r"has no argument 'max_epoch' \(did you mean max_epochs"),
    ]:
        cfg = train_config("scheduler=none", override)
        build_system(cfg)  # nothing else uses the key
        with pytest.raises(ConfigError, match=message):
            build(cfg.trainer, callbacks=[], logger=False)


def test_yaml_numbers_and_nulls_pass(train_config: Callable[..., Any]) -> None:
    from bevmtl.cli.train import build_system

    cfg = train_config(
        "optimizer.lr=1e-3",  # a float, as YAML's 1.0e-3
        "trainer.limit_train_batches=0.5",  # int | float
        "trainer.limit_val_batches=null",
        "trainer.devices=[0]",
        "trainer.precision=bf16-mixed",
    )
    assert isinstance(cfg.optimizer.lr, float)
    assert isinstance(OmegaConf.create("lr: 1e-3").lr, float)
    build_system(cfg)
    check_config(cfg.trainer, overrides={"callbacks": [], "logger": False})


def test_group_cases_cover_every_group(group_cases: list[tuple[str, tuple[str, ...]]]) -> None:
    groups = {p.name for p in CONF.iterdir() if p.is_dir()} - {"hydra", "paths"}
    covered = {o.split("=")[0].split("@")[0] for _, overrides in group_cases for o in overrides}
    assert groups <= covered, groups - covered
    launchers = {p.stem for p in (CONF / "hydra" / "launcher").glob("*.yaml")}
    assert {f"hydra/launcher={n}" for n in launchers} <= {o for _, ov in group_cases for o in ov}


def test_every_config_passes_the_checker(
    group_case: tuple[str, tuple[str, ...]], compose_cfg: Callable[..., Any], tmp_path: Path
) -> None:
    """Every option of every config group (conftest's ``group_case``) passes the checker;
    ``tests/test_configs.py`` then builds each."""
    primary, overrides = group_case
    cfg = compose_cfg(primary, overrides, tmp_path)
    for key in cfg:
        if key != "hydra":  # Hydra's own nodes are Hydra's to build
            check_config(cfg[key])


# ----------------------------------------------------------------------------- the checker


class Example:
    """A target with one parameter of each annotation the checker knows (string annotations:
    this module has ``from __future__ import annotations``)."""

    def __init__(
        self,
        count: int = 1,
        rate: float = 0.1,
        flag: bool = False,
        name: str = "a",
        limit: int | None = None,
        mode: Literal["mul", "sub"] = "mul",
        widths: list[float] | None = None,
        pair: tuple[float, float] = (0.0, 1.0),
        size: int | bool = 1,
        path: Path | None = None,
        root: str | os.PathLike[str] = ".",
        table: Mapping[str, Sequence[int]] | None = None,
        lr: float | torch.Tensor = 1.0,
        anything: Any = None,
        fn: Callable[[int], int] | None = None,
        grid: BEVGrid | None = None,
        device: torch.device | None = None,
        loose: int | Any = 0,
    ) -> None:
        """Takes every annotation the checker knows; builds nothing (only its signature counts)."""


def example(**kwargs: Any) -> dict[str, Any]:
    return {"_target_": f"{__name__}.Example", **kwargs}


def partly_resolvable(count: int, other: OnlyWhileTypeChecking | None = None) -> None:
    """``get_type_hints`` fails (a name imported only while type checking): annotations are
    then evaluated one by one."""


def takes_anything(count: int = 0, **kwargs: Any) -> None:
    """Unknown keys go to ``**kwargs``."""


def _refused(node: Any, message: str, **kwargs: Any) -> None:
    with pytest.raises(ConfigError, match=message) as err:
        check_config(node, **kwargs)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "args",
    [
        {"count": 3, "rate": 1, "flag": True, "name": "x", "limit": None, "mode": "sub"},
        {"widths": [1, 2.5], "pair": [0, 1.5], "size": True, "path": "a/b", "root": "c"},
        {"table": {"a": [1, 2]}, "lr": 0.1, "anything": "x", "fn": "not checked"},
        {"grid": {"resolution": 0.1}, "device": "cuda", "lr": torch.tensor(0.1), "path": Path(".")},
        {"limit": 3, "widths": None, "table": None, "size": 2, "pair": (1.0, 2.0), "loose": "x"},
    ],
)
def test_checker_accepts(args: dict[str, Any]) -> None:
    check_config(example(**args))
    check_config(OmegaConf.create(example(**{k: v for k, v in args.items() if _plain(v)})))


def _plain(value: Any) -> bool:
    return not isinstance(value, torch.Tensor | Path)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ({"count": "3"}, r"^ex\.count: expected int, got '3' \(str\)$"),
        ({"count": True}, r"^ex\.count: expected int, got True \(bool\)$"),
        ({"count": 1.5}, r"^ex\.count: expected int, got 1\.5 \(float\)$"),
        ({"rate": "fast"}, r"^ex\.rate: expected float, got 'fast' \(str\)$"),
        ({"rate": False}, r"^ex\.rate: expected float, got False \(bool\)$"),
        ({"flag": 1}, r"^ex\.flag: expected bool, got 1 \(int\)$"),
        ({"name": 3}, r"^ex\.name: expected str, got 3 \(int\)$"),
        ({"limit": "x"}, r"^ex\.limit: expected int or None, got 'x' \(str\)$"),
        ({"mode": "div"}, r"^ex\.mode: expected one of 'mul', 'sub', got 'div' \(str\)$"),
        ({"widths": [1, "x"]}, r"^ex\.widths\[1\]: expected float, got 'x' \(str\)$"),
        ({"widths": "1,2"}, r"^ex\.widths: expected list of float or None, got '1,2' \(str\)$"),
        ({"pair": [1, 2, 3]}, r"^ex\.pair: expected list of 2 \(float, float\), got \[1, 2, 3\]"),
        ({"size": "big"}, r"^ex\.size: expected int or bool, got 'big' \(str\)$"),
        ({"path": 3}, r"^ex\.path: expected a path \(str\) or None, got 3 \(int\)$"),
        ({"table": {"a": [1, "x"]}}, r"^ex\.table\.a\[1\]: expected int, got 'x' \(str\)$"),
        ({"lr": "fast"}, r"^ex\.lr: expected float or Tensor, got 'fast' \(str\)$"),
        (
            {"cuont": 1},
            r"^ex\.cuont: test_config_types\.Example has no argument 'cuont' \(did you ",
        ),
        ({"zzz": 1}, r"^ex\.zzz: .*no argument 'zzz' \(it takes count, rate, flag, name, "),
    ],
)
def test_checker_refuses(args: dict[str, Any], message: str) -> None:
    _refused(example(**args), message, key="ex")
    _refused(OmegaConf.create({"ex": example(**args)}).ex, message)  # the key from the node


def test_unknown_key_suggests_close_matches() -> None:
    _refused(example(cuont=1), r"did you mean count\?\)$")
    check_config({"_target_": f"{__name__}.takes_anything", "cuont": 1, "count": 2})
    _refused({"_target_": f"{__name__}.takes_anything", "count": "2"}, r"^count: expected int")


def test_nested_nodes_partials_positionals_and_overrides() -> None:
    grid = {"_target_": "bevmtl.geometry.BEVGrid", "resolution": "fine"}
    _refused(example(grid=grid), r"^grid\.resolution: expected float, got 'fine'")
    _refused({"models": [example(), example(count="x")]}, r"^models\[1\]\.count: expected int")
    _refused({"tasks": {"a": example(mode=1)}}, r"^tasks\.a\.mode: expected one of")
    check_config(example(grid={**grid, "resolution": 0.2}))  # the built grid itself: not checked
    check_config({"_target_": f"{__name__}.partly_resolvable", "_partial_": True})
    # a partial's null may be a placeholder its caller fills in; other values are checked
    check_config(example(_partial_=True, count=None, pair=None))
    _refused(example(_partial_=True, count="x"), r"^count: expected int")
    _refused(example(count=None), r"^count: expected int, got None")
    _refused({"_target_": f"{__name__}.partly_resolvable", "count": "x"}, r"^count: expected int")
    check_config({"_target_": f"{__name__}.partly_resolvable", "count": 1, "other": "any"})
    _refused(example(_args_=["x"]), r"^_args_\[0\]: expected int, got 'x'")
    _refused(example(_args_=[1] * 19), r"^_args_: .*Example takes 18 positional arguments, got 19")
    _refused(example(), r"^count: expected int, got 'x'", overrides={"count": "x"})
    # not instantiated by Hydra (_recursive_: false): passed on as a config, not checked
    check_config(example(_recursive_=False, grid=grid))


def test_interpolated_values_name_their_source() -> None:
    cfg = OmegaConf.create({"epochs": "abc", "sched": example(count="${epochs}"), "opt": example()})
    _refused(cfg.sched, r"^epochs \(as sched\.count\): expected int, got 'abc' \(str\)$")
    cfg = OmegaConf.create({"widths": [1, 2], "head": example(count="${len:${widths}}x")})
    _refused(cfg.head, r"^head\.count \(\$\{len:\$\{widths\}\}x\): expected int, got '2x'")
    cfg = OmegaConf.create({"opt": example(rate="slow"), "module": {"opt": "${opt}"}})
    _refused(cfg.module, r"^opt\.rate: expected float")  # the key to override: opt.rate
    missing = OmegaConf.create(example(count="???", rate="${nowhere}"))
    check_config(missing)  # left to Hydra, which names them itself


def test_build_raises_before_instantiating() -> None:
    with pytest.raises(ConfigError, match=r"^x_range\[0\]: expected float"):
        build({"_target_": "bevmtl.geometry.BEVGrid", "x_range": ["a", 1.0]})
    grid = build({"_target_": "bevmtl.geometry.BEVGrid", "x_range": [0, 12.8], "resolution": 0.2})
    assert grid.shape[0] == 64
