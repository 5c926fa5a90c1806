"""What every command-line tool shares: one-line errors, and composing a packaged config.

A bad input (a data file, a checkpoint, a grid, a manifest, an export setting, a config key) is
reported as one line on stderr, ``bevmtl-<command>: error: <message naming the file or key>``,
and the tool exits with code 2 (argparse's code for a usage error). Set ``BEVMTL_TRACEBACK=1``
to get the full traceback instead, for debugging. Anything else (a bug) still raises with its
traceback.
"""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, NoReturn

from bevmtl.errors import BEVMTLError

if TYPE_CHECKING:
    from omegaconf import DictConfig

__all__ = [
    "EXIT_ERROR",
    "TRACEBACK_ENV",
    "TTA_MODES",
    "cli_errors",
    "compose_config",
    "error_message",
    "parse_decode_options",
]

# A third-party deprecation notice that Lightning prints on the first batch of every run; it says
# nothing to a user of these tools and would break the one-line error contract on stderr.
warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")

#: The exit code of a command stopped by a bad input.
EXIT_ERROR = 2
#: The environment variable that shows the traceback of such an error.
TRACEBACK_ENV = "BEVMTL_TRACEBACK"

#: ``--tta`` choices: ``bevmtl.models.multitask.TEST_TIME_AUGMENTATIONS``, spelled out here so
#: that a command's ``--help`` does not import torch (a test keeps the two equal).
TTA_MODES = ("none", "mirror", "shift", "mirror_shift")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def error_message(err: BaseException) -> str | None:
    """The one-line message of a project error, or None for anything else (a bug).

    Hydra wraps errors raised while it instantiates a config (``InstantiationException``);
    the project error that caused one is reported with the key Hydra names. OmegaConf errors
    (a missing ``???`` value, a key that is not in the config) are config errors.
    """
    from omegaconf.errors import OmegaConfBaseException

    seen: set[int] = set()
    node: BaseException | None = err
    while node is not None and id(node) not in seen:
        seen.add(id(node))
        if isinstance(node, BEVMTLError):
            return _one_line(str(node))
        node = node.__cause__ or node.__context__
    try:
        from hydra.errors import InstantiationException
    except ImportError:  # pragma: no cover - hydra is a dependency
        InstantiationException = ()  # type: ignore[assignment,misc]
    if isinstance(err, InstantiationException):
        cause = err.__cause__
        text = _one_line(str(err))
        if isinstance(cause, (ValueError, TypeError)):
            key = text.rsplit("full_key:", 1)[-1].strip() if "full_key:" in text else ""
            return f"{key}: {_one_line(str(cause))}" if key else _one_line(str(cause))
        return text
    if isinstance(err, OmegaConfBaseException):
        return _one_line(str(err))
    return None


@contextlib.contextmanager
def cli_errors(prog: str) -> Iterator[None]:
    """Project errors raised inside become one line on stderr and exit code 2.

    Use it as ``with cli_errors("bevmtl-eval"): ...`` inside a Hydra task function (Hydra would
    otherwise print its own report), or as a decorator of an argparse ``main``.
    """
    try:
        yield
    except Exception as err:
        message = error_message(err)
        if message is None or os.environ.get(TRACEBACK_ENV, "") not in ("", "0"):
            raise
        print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
        raise SystemExit(EXIT_ERROR) from None


def compose_config(name: str, overrides: Sequence[str]) -> DictConfig:
    """The packaged config ``name`` (``bevmtl/conf/<name>.yaml``: train, eval, ...) with Hydra
    command-line ``overrides``, composed outside a Hydra app (for a tool that runs another's
    job, as the main job runs training and evaluation)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        return compose(name, overrides=list(overrides))


def parse_decode_options(
    items: Sequence[str], error: Callable[[str], NoReturn]
) -> dict[str, dict[str, str]]:
    """``--decode TASK.OPTION=VALUE`` arguments as task -> option -> value (strings; the task's
    ``set_decode_options`` casts them). ``error`` (an argparse parser's) gets one line for an
    argument of another form."""
    decode: dict[str, dict[str, str]] = {}
    for item in items:
        key, eq, value = item.partition("=")
        task, dot, option = key.partition(".")
        if not (eq and dot and task and option and value):
            error(f"--decode takes TASK.OPTION=VALUE, got {item!r}")
        decode.setdefault(task, {})[option] = value
    return decode
