"""Hydra glue: the resolvers the configs use and the one place that instantiates them.

Classes know nothing of configs (DESIGN.md §6); Hydra only calls their constructors with plain
Python values (``_convert_="all"``), so no ``DictConfig`` reaches a module, a checkpoint or an
exported graph.
"""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = ["build", "register_resolvers", "to_plain"]


def register_resolvers() -> None:
    """Register ``${len:...}`` (derived sizes such as the number of BEV channels)."""
    if not OmegaConf.has_resolver("len"):
        OmegaConf.register_new_resolver("len", lambda x: len(x))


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
