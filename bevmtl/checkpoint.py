"""Checkpoints as untrusted files: read them, rebuild their model from an allow-list, check fit.

A bevmtl checkpoint is a Lightning checkpoint whose ``hyper_parameters["config"]`` holds the
resolved run config; ``config["model"]`` is a Hydra node (``_target_`` entries) that rebuilds
the ``MultiTaskModel``. The tensors load with ``torch.load(weights_only=True)``, but the config
would still run code if it were handed to ``hydra.utils.instantiate`` as it is: a ``_target_``
can name any importable callable (``shutil.copyfile``, ``builtins.open``, ``torch.load`` ...).
So before anything is built, :func:`check_targets` walks the whole stored node (nested dicts,
lists, ``_args_``, ``_partial_`` nodes) and refuses it unless every ``_target_`` is trusted:

* **bevmtl's own layers**: a class defined in a ``bevmtl`` module (``bevmtl.models``,
  ``bevmtl.heads``, ``bevmtl.tasks``, ``bevmtl.losses``, ...) that is a ``torch.nn.Module``, and
  the value type ``bevmtl.geometry.BEVGrid``. Only modules named ``bevmtl`` or ``bevmtl.*`` are
  imported to find out; bevmtl functions (file writers, CLIs) and data modules are refused.
* **plugin targets**: the exact dotted names an installed package declares under the
  ``bevmtl.trusted_targets`` entry-point group (see :data:`ENTRY_POINT_GROUP`), e.g. in its
  ``pyproject.toml``::

      [project.entry-points."bevmtl.trusted_targets"]
      bev_semseg_task = "bev_semseg.task:BEVSemSegTask"
      bev_semseg_head = "bev_semseg.head:BEVSemSegHead"

  (``module:attribute`` is trusted as ``module.attribute``; nothing is imported to read it).
* **the operator's word**: names passed as ``trusted`` here, i.e. ``trusted_targets=[...]`` on
  the ``bevmtl-eval/-export/-viz`` command line or ``--trust-target`` of ``bevmtl-infer``.

A stored string that still holds an OmegaConf interpolation (``${...}``) is refused too: a
resolved config has none, and resolvers such as ``oc.create`` could build a node that the walk
never saw. Every refusal is a :class:`CheckpointError` with one line naming the file, the key and
the target, and how to allow it.
"""

from __future__ import annotations

import importlib
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from bevmtl.errors import BEVMTLError
from bevmtl.geometry import BEVGrid

if TYPE_CHECKING:
    from bevmtl.models.multitask import MultiTaskModel

__all__ = [
    "ENTRY_POINT_GROUP",
    "CheckpointError",
    "apply_decode_options",
    "apply_test_time_augmentation",
    "apply_trained_data",
    "build_model",
    "check_data",
    "check_state_dict",
    "check_targets",
    "checkpoint_paths",
    "checkpoint_where",
    "grid_from_config",
    "is_url",
    "load_model",
    "load_with_data",
    "plugin_targets",
    "read_checkpoint",
    "task_options",
]

#: The entry-point group in which an installed plugin declares the ``_target_`` names it trusts.
ENTRY_POINT_GROUP = "bevmtl.trusted_targets"

#: Non-module bevmtl classes that a stored model config may build (plain value types).
_VALUE_TYPES: tuple[type, ...] = (BEVGrid,)

_HOW_TO_ALLOW = (
    "a plugin declares its classes in the '{group}' entry-point group; an operator who trusts "
    "this file passes trusted_targets=[{target}] (bevmtl-infer: --trust-target {target})"
)


class CheckpointError(BEVMTLError):
    """A checkpoint that is missing, unreadable, untrusted or does not fit the model."""


def is_url(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a URL (``scheme://...``) rather than a local file."""
    return "://" in str(path)


# ----------------------------------------------------------------------------- reading


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint dict at ``path``, read with ``torch.load(weights_only=True)``.

    Checks that it is a dict with a ``state_dict`` of tensors; raises ``CheckpointError`` with
    one line naming the file otherwise (missing, a folder, a URL, truncated, random bytes, a
    pickled list, a foreign file).
    """
    if is_url(path):
        raise CheckpointError(f"ckpt_path={path}: a URL; download the file and pass its path")
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"ckpt_path={p}: file not found")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for foreign or broken files
        why = " ".join(re.sub(r"\x1b\[[0-9;]*m", "", str(err)).split())[:200]
        raise CheckpointError(f"ckpt_path={p}: not a loadable checkpoint ({why})") from err
    if not isinstance(ckpt, dict):
        raise CheckpointError(
            f"ckpt_path={p}: holds a {type(ckpt).__name__}, not a checkpoint dict"
        )
    state = ckpt.get("state_dict")
    if not isinstance(state, Mapping) or not all(
        isinstance(v, torch.Tensor) for v in state.values()
    ):
        raise CheckpointError(f"ckpt_path={p}: no 'state_dict' of tensors in it")
    return ckpt


def stored_config(ckpt: Mapping[str, Any], path: str | os.PathLike[str]) -> dict[str, Any]:
    """The run config stored in a checkpoint (``hyper_parameters["config"]``, with ``model``)."""
    hparams = ckpt.get("hyper_parameters")
    config = hparams.get("config") if isinstance(hparams, Mapping) else None
    if not isinstance(config, dict) or not isinstance(config.get("model"), Mapping):
        raise CheckpointError(f"ckpt_path={path}: no bevmtl model config in its hyper_parameters")
    return config


# ----------------------------------------------------------------------------- trust


def plugin_targets() -> frozenset[str]:
    """Dotted names declared by installed packages under :data:`ENTRY_POINT_GROUP`."""
    from importlib.metadata import entry_points

    names = set()
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        module, _, attr = ep.value.partition(":")
        names.add(f"{module.strip()}.{attr.strip()}" if attr else module.strip())
    return frozenset(names)


def _is_own_layer(target: str) -> bool:
    """Whether ``target`` names a bevmtl ``nn.Module`` class or value type (imports only
    ``bevmtl`` modules to find out)."""
    if target != "bevmtl" and not target.startswith("bevmtl."):
        return False
    parts = target.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        module_name = ".".join(parts[:cut])
        try:
            obj: Any = importlib.import_module(module_name)
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        break
    else:
        return False
    if not isinstance(obj, type):
        return False
    home = getattr(obj, "__module__", "")
    if home != "bevmtl" and not home.startswith("bevmtl."):
        return False  # re-exported from elsewhere (torch, numpy, ...)
    return issubclass(obj, (torch.nn.Module, *_VALUE_TYPES))


def _walk(node: Any, key: str) -> Iterable[tuple[str, Any, Any]]:
    """``(key, node, value)`` for every dict entry and list item below ``node``."""
    if isinstance(node, Mapping):
        for k, v in node.items():
            sub = f"{key}.{k}" if key else str(k)
            yield sub, node, v
            yield from _walk(v, sub)
    elif isinstance(node, (list, tuple)):
        for i, v in enumerate(node):
            sub = f"{key}[{i}]"
            yield sub, node, v
            yield from _walk(v, sub)


def check_targets(
    node: Any, where: str, key: str = "model", trusted: Iterable[str] = ()
) -> list[str]:
    """Refuse ``node`` (a stored config) unless every ``_target_`` in it is trusted.

    Args:
        node: the plain config (dicts, lists, scalars).
        where: what to name in the error (``ckpt_path=...``).
        key: the node's key in the stored config (for the error).
        trusted: extra dotted names the operator trusts.

    Returns:
        The targets found, in walk order.

    Raises:
        CheckpointError: one line naming the key and target and how to allow it.
    """
    extra = frozenset(str(t) for t in trusted)
    plugins: frozenset[str] | None = None
    found = []
    for sub, parent, value in _walk(node, key):
        if isinstance(value, str) and "${" in value:
            raise CheckpointError(
                f"{where}: {sub} holds an unresolved interpolation {value[:80]!r}; a stored "
                "config must be resolved"
            )
        if not (isinstance(parent, Mapping) and sub.endswith("._target_")):
            continue
        if not isinstance(value, str):
            raise CheckpointError(f"{where}: {sub} must be a dotted name, got {value!r}")
        found.append(value)
        if value in extra or _is_own_layer(value):
            continue
        if plugins is None:
            plugins = plugin_targets()
        if value in plugins:
            continue
        raise CheckpointError(
            f"{where}: {sub}={value!r} is not an allowed target; "
            + _HOW_TO_ALLOW.format(group=ENTRY_POINT_GROUP, target=value)
        )
    return found


# ----------------------------------------------------------------------------- rebuilding


def build_model(
    model_config: Mapping[str, Any], where: str, trusted: Iterable[str] = ()
) -> torch.nn.Module:
    """Rebuild a model from a stored (untrusted) config after :func:`check_targets`."""
    from bevmtl.config import build

    check_targets(model_config, where, "model", trusted)
    try:
        model: torch.nn.Module = build(dict(model_config))
        return model
    except Exception as err:
        why = " ".join(str(err).split())[:300]
        raise CheckpointError(f"{where}: its model config does not build ({why})") from err


def check_state_dict(
    model: torch.nn.Module, state: Mapping[str, torch.Tensor], where: str, prefix: str = ""
) -> None:
    """Raise one line naming the first missing, unexpected or misshapen tensor, if any.

    ``prefix`` is stripped from the stored keys (Lightning stores ``model.<name>``).
    """
    stored = {k.removeprefix(prefix): v for k, v in state.items()}
    own = model.state_dict()
    missing = [k for k in own if k not in stored]
    unexpected = [k for k in stored if k not in own]
    shapes = [k for k in own if k in stored and tuple(stored[k].shape) != tuple(own[k].shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing (first {missing[0]})")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected (first {unexpected[0]})")
    if shapes:
        k = shapes[0]
        problems.append(
            f"{len(shapes)} of another shape (first {k}: stored {tuple(stored[k].shape)}, "
            f"model {tuple(own[k].shape)})"
        )
    if problems:
        raise CheckpointError(
            f"{where}: weights do not fit the model: {'; '.join(problems)} tensors"
        )


#: What ``load_model`` takes: one checkpoint path, or several (an ensemble).
CheckpointPaths = str | os.PathLike[str] | Sequence[str | os.PathLike[str]]


def checkpoint_paths(value: Any) -> list[str]:
    """``value`` (one path, or a list of them: a Hydra ``ckpt_path=[a.ckpt,b.ckpt]``) as a list
    of path strings; ``CheckpointError`` for an empty list or an entry that is no path."""
    if isinstance(value, (str, os.PathLike)):
        return [os.fspath(value)]
    if isinstance(value, Sequence) or type(value).__name__ == "ListConfig":
        items = list(value)
        bad = [x for x in items if not isinstance(x, (str, os.PathLike))]
        if not items or bad:
            raise CheckpointError(
                f"ckpt_path={items}: expected a checkpoint path or a non-empty list of them"
            )
        return [os.fspath(x) for x in items]
    raise CheckpointError(f"ckpt_path={value!r}: expected a checkpoint path or a list of them")


def checkpoint_where(value: Any) -> str:
    """``ckpt_path=a.ckpt`` (or ``ckpt_path=a.ckpt, b.ckpt`` for an ensemble): how a message
    names the checkpoints ``value`` holds (``checkpoint_paths``)."""
    return f"ckpt_path={', '.join(checkpoint_paths(value))}"


def _load_one(path: str, trusted: Iterable[str]) -> tuple[MultiTaskModel, dict[str, Any]]:
    from bevmtl.models.multitask import MultiTaskModel

    where = f"ckpt_path={path}"
    ckpt = read_checkpoint(path)
    config = stored_config(ckpt, path)
    model = build_model(config["model"], where, trusted)
    state = ckpt["state_dict"]
    check_state_dict(model, state, where, prefix="model.")
    model.load_state_dict({k.removeprefix("model."): v for k, v in state.items()})
    require_model_type(model, MultiTaskModel, where)
    assert isinstance(model, MultiTaskModel)
    return model.eval(), config


def _check_members(paths: Sequence[str], loaded: Sequence[tuple[Any, dict[str, Any]]]) -> None:
    """``CheckpointError`` naming the file of the first ensemble member that does not fit the
    first checkpoint: another data contract (``TRAINED_DATA_KEYS``), other tasks (names, task
    classes and the ``classes`` of their ``Task.export_info``, in order), or raw outputs of other
    keys or shapes for one window of zeros (a head at another stride or with more classes).
    Decode settings may differ: the first checkpoint's are set on every member."""
    first_model, first_config = loaded[0]
    first_data = first_config.get("data") or {}
    grid = grid_from_config(first_config, f"ckpt_path={paths[0]}")
    channels = len(first_data.get("channels") or ())
    window = torch.zeros(1, int(first_data.get("num_frames", 3)), channels, *grid.shape)

    def outputs(model: Any) -> dict[str, dict[str, tuple[int, ...]]]:
        with torch.no_grad():
            raw = model({"bev": window})
        return {t: {k: tuple(v.shape) for k, v in o.items()} for t, o in raw.items()}

    def tasks(model: Any) -> dict[str, str]:
        return {
            n: f"a {type(t).__name__} of classes {t.export_info().get('classes')}"
            for n, t in model.named_tasks()
        }

    want_tasks, want_outputs = tasks(first_model), outputs(first_model) if channels else None
    for p, (model, config) in zip(paths[1:], loaded[1:], strict=True):
        data = config.get("data") or {}
        for key in TRAINED_DATA_KEYS:
            if data.get(key) != first_data.get(key):
                raise CheckpointError(
                    f"ckpt_path={p}: trained with data.{key}={data.get(key)}, but "
                    f"{paths[0]} with {first_data.get(key)}: an ensemble's members must "
                    "see the same input"
                )
        own = tasks(model)
        for name in sorted(set(own) | set(want_tasks)):
            if own.get(name) != want_tasks.get(name):
                raise CheckpointError(
                    f"ckpt_path={p}: task {name!r} is {own.get(name, 'absent')}, in "
                    f"{paths[0]} {want_tasks.get(name, 'absent')}: an ensemble's members must "
                    "have the same tasks"
                )
        if want_outputs is not None and (got := outputs(model)) != want_outputs:
            name = next(n for n in want_outputs if got.get(n) != want_outputs[n])
            raise CheckpointError(
                f"ckpt_path={p}: task {name!r} outputs {got.get(name)}, in {paths[0]} "
                f"{want_outputs[name]}: an ensemble's members must have the same outputs"
            )


def load_model(
    path: CheckpointPaths, trusted: Iterable[str] = ()
) -> tuple[MultiTaskModel, dict[str, Any]]:
    """``(MultiTaskModel in eval mode, its stored run config)`` rebuilt from a checkpoint.

    Only allow-listed targets are built (module docstring); ``trusted`` adds the operator's.
    Raises ``CheckpointError`` (one line) for every way the file can be wrong, a model that
    is not a ``MultiTaskModel`` included.

    Several paths build a ``bevmtl.models.ensemble.ModelEnsemble`` of their models (each file
    checked as one is). They must have been trained on the same data contract (grid,
    channels, T, label rule: ``TRAINED_DATA_KEYS``) and have the same tasks, classes and raw
    output shapes (``_check_members``: a ``CheckpointError`` names the first file that does
    not fit); the config returned is the first one's, with ``"ensemble"``: the paths in order.
    Its decode options (threshold ...) are the first checkpoint's, set on every member.
    """
    paths = checkpoint_paths(path)
    trusted = tuple(trusted)
    if len(paths) == 1:
        return _load_one(paths[0], trusted)
    from bevmtl.models.ensemble import ModelEnsemble

    loaded = [_load_one(p, trusted) for p in paths]
    _check_members(paths, loaded)
    members = [model for model, _ in loaded]
    options = {name: task.decode_options() for name, task in members[0].named_tasks()}
    try:
        ensemble = ModelEnsemble(members)
    except ValueError as err:  # a task without a view rule (the members agree, checked above)
        raise CheckpointError(f"ckpt_path={paths[0]}: {err}") from err
    ensemble.set_decode_options(options)
    config = dict(loaded[0][1])
    config["ensemble"] = list(paths)
    return ensemble.eval(), config


def load_with_data(
    path: CheckpointPaths, data_cfg: Any, trusted: Iterable[str] = ()
) -> tuple[MultiTaskModel, dict[str, Any], Any]:
    """``(model, stored config, data module)`` for a tool that runs a checkpoint on data.

    The composed ``data_cfg`` (a ``DictConfig``) takes the checkpoint's grid, channels, T and
    label rule (``apply_trained_data``; the user chose only where the data is), is built, and
    asked for what the model's tasks need (``MultiTaskModel.data_requests``).
    """
    from bevmtl.config import build

    model, config = load_model(path, trusted)
    where = checkpoint_where(path)
    apply_trained_data(data_cfg, config, where)
    datamodule = build(data_cfg)
    check_data(config, datamodule, where)  # a mixed module's sources follow data.grid
    datamodule.request(model.data_requests())
    return model, config, datamodule


# ----------------------------------------------------------------------------- data


def grid_from_config(config: Mapping[str, Any], where: str) -> BEVGrid:
    """The BEV grid a checkpoint was trained on (``config["data"]["grid"]``)."""
    data = config.get("data")
    grid = data.get("grid") if isinstance(data, Mapping) else None
    if not isinstance(grid, Mapping):
        raise CheckpointError(f"{where}: no data.grid in its stored config")
    try:
        return BEVGrid.from_dict(grid)
    except BEVMTLError as err:
        raise CheckpointError(f"{where}: stored data.grid: {err}") from err


#: The data settings that shape the network's input: taken from the checkpoint, not retyped.
TRAINED_DATA_KEYS: tuple[str, ...] = ("grid", "channels", "num_frames", "label_rule")


def apply_trained_data(data_cfg: Any, config: Mapping[str, Any], where: str) -> None:
    """Set the data config's grid, channels, T and label rule to the checkpoint's (in place).

    ``data_cfg`` is the composed ``data`` node (a ``DictConfig``); the user chooses only where
    the data is and which split, the checkpoint decides what the network sees. A mixed data
    module's sources interpolate ``data.grid`` etc. and follow.
    """
    from omegaconf import OmegaConf, open_dict

    trained = config.get("data")
    if not isinstance(trained, Mapping):
        raise CheckpointError(f"{where}: no data config in the checkpoint")
    with open_dict(data_cfg):
        for key in TRAINED_DATA_KEYS:
            if key in trained:
                value = trained[key]
                data_cfg[key] = (
                    OmegaConf.create(value) if isinstance(value, (dict, list)) else value
                )


def check_data(config: Mapping[str, Any], datamodule: Any, where: str) -> None:
    """Raise unless ``datamodule``'s grid, channels and T are those the checkpoint trained on."""
    trained = config.get("data") or {}
    now: dict[str, Any] = {
        "num_frames": datamodule.num_frames,
        "channels": list(datamodule.encoder.channels),
    }
    for key, value in now.items():
        if key in trained and trained[key] != value:
            raise CheckpointError(
                f"{where}: trained with data.{key}={trained[key]}, configured {value}"
            )
    if "grid" in trained:
        grid = grid_from_config(config, where)
        if grid.to_dict() != datamodule.grid.to_dict():
            raise CheckpointError(
                f"{where}: trained on grid {_grid_text(grid)}, configured "
                f"{_grid_text(datamodule.grid)}"
            )


def _grid_text(grid: BEVGrid) -> str:
    return (
        f"x {list(grid.x_range)} y {list(grid.y_range)} z {list(grid.z_range)} at "
        f"{grid.resolution} m ({grid.H} x {grid.W})"
    )


def require_model_type(model: Any, cls: type, where: str) -> None:
    """Raise unless ``model`` is a ``cls`` (one line)."""
    if not isinstance(model, cls):
        raise CheckpointError(
            f"{where}: holds a {type(model).__name__}, not a bevmtl {cls.__name__}"
        )


def task_options(options: Any, where: str, value: str = "value") -> dict[str, Any]:
    """A config node of task -> option -> ``value`` (``decode``, ``sweep``) as plain dicts;
    ``{}`` for ``None`` or empty. ``ConfigError`` naming ``where`` for another shape."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    from bevmtl.errors import ConfigError

    if isinstance(options, DictConfig | ListConfig):
        options = OmegaConf.to_container(options, resolve=True)
    if not options:
        return {}
    if not isinstance(options, Mapping) or any(
        not isinstance(v, Mapping) for v in options.values()
    ):
        raise ConfigError(f"{where}: expected task -> {{option: {value}}}, got {options!r}")
    return {str(task): dict(opts) for task, opts in options.items()}


def apply_decode_options(model: MultiTaskModel, options: Any, where: str) -> None:
    """Set the decode options ``options`` (task -> option -> value, e.g. a config's ``decode``
    node; ``None`` or empty: nothing) on ``model``'s tasks; ``ConfigError`` naming ``where``
    and the option for an unknown task or option or a bad value."""
    from bevmtl.errors import ConfigError

    options = task_options(options, where)
    if not options:
        return
    try:
        model.set_decode_options(options)
    except ValueError as err:
        raise ConfigError(f"{where}: {err}") from None


def apply_test_time_augmentation(
    model: MultiTaskModel, mode: Any, grid: BEVGrid, where: str
) -> None:
    """``model.set_test_time_augmentation(mode, grid)`` (``None``: ``none``); ``ConfigError``
    naming ``where`` for an unknown mode, an asymmetric grid or a task without a mirror rule."""
    from bevmtl.errors import ConfigError

    try:
        model.set_test_time_augmentation("none" if mode is None else str(mode), grid)
    except ValueError as err:
        raise ConfigError(f"{where}: {err}") from None


def names(values: Sequence[Any] | None) -> tuple[str, ...]:
    """Operator-trusted target names from a config list (``None`` -> none)."""
    return tuple(str(v) for v in (values or ()))
