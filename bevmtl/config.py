"""Hydra glue: the resolvers the configs use and the one place that instantiates them.

Classes know nothing of configs (DESIGN.md §6); Hydra only calls their constructors with plain
Python values (``_convert_="all"``), so no ``DictConfig`` reaches a module, a checkpoint or an
exported graph.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = ["build", "register_resolvers", "to_plain"]


def register_resolvers() -> None:
    """Register the resolvers that derive sizes in the configs instead of retyping them.

    ``${len:list}`` its length (BEV channels -> a head's in_channels); ``${take:list,n}`` its
    first n items (the backbone's enc1..enc3 widths -> the motion head's current_channels);
    ``${last_or:list,default}`` its last item, or ``default`` when the list is null (the
    backbone's stride-1 width: its last decoder width, else its stem width); ``take`` of null is
    null, and ``${not_null:x}`` says whether x is set (is there a backbone to share?).
    """
    resolvers: dict[str, Callable[..., Any]] = {
        "len": lambda x: len(x),
        # a container, not a list: OmegaConf.resolve can only store containers in list slots
        "take": lambda x, n: None if x is None else OmegaConf.create(list(x)[: int(n)]),
        "not_null": lambda x: x is not None,
        "last_or": lambda x, default: default if x is None else list(x)[-1],
    }
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


def build(cfg: Any, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate`` with plain containers for every argument."""
    from hydra.utils import instantiate

    return instantiate(cfg, _convert_="all", **kwargs)


def to_plain(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as plain dicts/lists, without Hydra's own node."""
    keys = [str(k) for k in cfg if k != "hydra"]
    plain = OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=True)
    assert isinstance(plain, dict)
    return {str(k): v for k, v in plain.items()}


register_resolvers()
