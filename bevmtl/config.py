"""Hydra glue: the resolvers the configs use and the one place that instantiates them.

Classes know nothing of configs (DESIGN.md §6); Hydra only calls their constructors with plain
Python values (``_convert_="all"``), so no ``DictConfig`` reaches a module, a checkpoint or an
exported graph.
"""

from __future__ import annotations

import collections.abc
import difflib
import functools
import inspect
import numbers
import os
import pathlib
import re
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, Union

from omegaconf import DictConfig, ListConfig, OmegaConf

from bevmtl.errors import BEVMTLError, ConfigError

__all__ = ["build", "check_config", "register_resolvers", "to_plain"]


def register_resolvers() -> None:
    """Register the resolvers that derive sizes in the configs instead of retyping them.

    ``${len:list}``: its length (the BEV channels -> the motion head's ``in_channels``). The
    widths a head takes from the backbone are not interpolated: the task binds its head's
    ``_partial_`` factory to the backbone's ``out_channels`` (``Task.bind``).
    """
    resolvers: dict[str, Callable[..., Any]] = {
        "len": lambda x: len(x),
    }
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


def build(cfg: Any, **kwargs: Any) -> Any:
    """``hydra.utils.instantiate`` with plain containers for every argument.

    Every call the config describes is checked first (``check_config``), so a wrongly typed or
    unknown key is a ``ConfigError`` naming it rather than an error deep inside the target; a
    project error a constructor raises (its range checks) comes out as itself, not wrapped in
    Hydra's ``InstantiationException``.
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    check_config(cfg, overrides=kwargs)
    try:
        return instantiate(cfg, _convert_="all", **kwargs)
    except InstantiationException as err:
        cause = err.__cause__
        if isinstance(cause, BEVMTLError):  # a constructor's own check: it names the key
            raise cause from cause.__cause__
        raise


def to_plain(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as plain dicts/lists, without Hydra's own node."""
    keys = [str(k) for k in cfg if k != "hydra"]
    plain = OmegaConf.to_container(OmegaConf.masked_copy(cfg, keys), resolve=True)
    assert isinstance(plain, dict)
    return {str(k): v for k, v in plain.items()}


# ----------------------------------------------------------------------------- argument checks
#
# Before Hydra calls anything, every ``_target_`` node's arguments are held against the target's
# signature: a key it does not take, or a value its annotation rules out, is a ``ConfigError``
# naming the full config key. Only simple annotations are checked (see ``check_config``); the
# target's own checks (ranges, consistency) stay in the target.

#: Hydra's own keys in a ``_target_`` node: not arguments of the target.
_HYDRA_KEYS = frozenset({"_target_", "_args_", "_partial_", "_convert_", "_recursive_"})
#: What YAML gives besides containers.
_SCALARS = (str, int, float, bool, type(None))
_SEQUENCES: tuple[Any, ...] = (
    list,
    tuple,
    collections.abc.Sequence,
    collections.abc.MutableSequence,
)
_MAPPINGS: tuple[Any, ...] = (dict, collections.abc.Mapping, collections.abc.MutableMapping)
_ITERABLES: tuple[Any, ...] = (collections.abc.Iterable, collections.abc.Collection)
_PATHS: tuple[Any, ...] = (pathlib.Path, pathlib.PurePath, os.PathLike)
_UNIONS: tuple[Any, ...] = (Union, types.UnionType)
_NONE = type(None)


class _Built:
    """Stands for the object a nested ``_target_`` node builds: its type is not checked."""

    def __repr__(self) -> str:
        return "<built object>"


_BUILT = _Built()
_MISSING = object()  # a value that does not resolve (Hydra reports it when it instantiates)
_UNRESOLVED = object()  # an annotation that does not evaluate (not checked)


@dataclass(frozen=True)
class _Mismatch:
    path: str  # the element within the value: "" (the value itself), "[1]", ".train[0]"
    expected: str
    value: Any


@dataclass(frozen=True)
class _Signature:
    keywords: tuple[str, ...]  # names a keyword argument can set
    positional: tuple[str, ...]  # names positional arguments fill, in order
    var_keyword: bool
    var_positional: bool
    hints: Mapping[str, Any]


def check_config(
    cfg: Any, key: str | None = None, overrides: Mapping[str, Any] | None = None
) -> None:
    """Check every call ``cfg`` describes against the signature of its ``_target_``.

    Walks ``cfg`` (a ``DictConfig``/``ListConfig`` or plain dicts and lists) and every nested
    ``_target_`` node, resolving interpolations as Hydra would. For each argument: the target
    must take it (a keyword it does not know, without ``**kwargs``, is an error listing close
    matches), and its value must fit the parameter's annotation. Checked annotations: ``int``
    (an int, not a bool), ``float`` (an int or a float), ``bool``, ``str``, ``None``, ``Path`` /
    ``os.PathLike`` (a str or a path), ``Literal[...]``, unions and ``Optional``, and
    ``list`` / ``tuple`` / ``Sequence`` (a list, not a str; fixed-length tuples by length) /
    ``Mapping`` / ``dict`` / ``Iterable`` of those, element by element. A class annotation
    accepts anything, except that in a union with a checked type other than ``None`` it takes
    only its instances among scalars (``lr: float | Tensor`` refuses ``'fast'``). ``Any``,
    callables, type variables and annotations that do not evaluate are not checked, nor are
    the objects nested nodes build. ``_partial_`` nodes: only the given arguments are checked
    (missing ones never are), and a ``null`` among them is not (a placeholder the partial's
    caller may fill in); ``_args_`` against the positional parameters.

    Args:
        cfg: the node to check.
        key: its full config key, for messages (default: the node's own key in its config).
        overrides: keyword arguments the caller adds (as ``build(cfg, **overrides)``).

    Raises:
        ConfigError: ``<full key>: expected <type>, got <value> (<type>)``, or an unknown key.
    """
    prefix = key if key is not None else _own_key(cfg)
    _walk(cfg, prefix, dict(overrides or {}))


def _own_key(node: Any) -> str:
    try:
        return str(node._get_full_key(None)) if OmegaConf.is_config(node) else ""
    except Exception:  # OmegaConf internals: a message without a prefix is still right
        return ""


def _join(key: str, name: Any) -> str:
    if isinstance(name, int):
        return f"{key}[{name}]"
    return f"{key}.{name}" if key else str(name)


def _get(node: Any, name: Any) -> Any:
    try:
        return node[name]
    except Exception:  # an unresolvable or missing (???) value: Hydra names it itself
        return _MISSING


#: An interpolation that only copies another key: ``${trainer.max_epochs}``.
_REFERENCE = re.compile(r"\$\{([A-Za-z_][\w.]*)\}")


def _child_key(parent: Any, name: Any, key: str, value: Any) -> str:
    """The key to name for ``parent[name]``, i.e. the one to override: the source of an
    interpolated node (``module.optimizer: ${optimizer}`` -> ``optimizer``) or leaf
    (``scheduler.T_max: ${trainer.max_epochs}`` -> ``trainer.max_epochs (as scheduler.T_max)``);
    a computed leaf (``${len:...}``) is named with its interpolation."""
    joined = _join(key, name)
    if not OmegaConf.is_config(parent):
        return joined
    try:
        if not OmegaConf.is_interpolation(parent, name):
            return joined
        if OmegaConf.is_config(value):
            return _own_key(value) or joined
        raw = str(parent._get_node(name)._value())
    except Exception:  # OmegaConf internals
        return joined
    source = _REFERENCE.fullmatch(raw)
    return f"{source.group(1)} (as {joined})" if source else f"{joined} ({raw})"


def _is_mapping(node: Any) -> bool:
    return isinstance(node, DictConfig | Mapping)


def _is_sequence(node: Any) -> bool:
    return isinstance(node, ListConfig | list | tuple)


def _walk(node: Any, key: str, overrides: Mapping[str, Any]) -> None:
    if _is_mapping(node):
        if "_target_" in node:
            _check_call(node, key, overrides)
            return
        for name in list(node.keys()):
            value = _get(node, name)
            if _is_mapping(value) or _is_sequence(value):
                _walk(value, _child_key(node, name, key, value), {})
    elif _is_sequence(node):
        for i in range(len(node)):
            value = _get(node, i)
            if _is_mapping(value) or _is_sequence(value):
                _walk(value, _child_key(node, i, key, value), {})


def _plain(value: Any, key: str, recursive: bool) -> Any:
    """``value`` as the plain Python Hydra passes (``_convert_="all"``), nested ``_target_``
    nodes checked (when Hydra builds them) and replaced by ``_BUILT``."""
    if _is_mapping(value):
        if "_target_" in value:
            if recursive:
                _walk(value, key, {})
            return _BUILT
        out = {}
        for name in list(value.keys()):
            item = _get(value, name)
            sub = _child_key(value, name, key, item)
            out[name] = _BUILT if item is _MISSING else _plain(item, sub, recursive)
        return out
    if _is_sequence(value):
        items = [_get(value, i) for i in range(len(value))]
        return [
            _BUILT if v is _MISSING else _plain(v, _child_key(value, i, key, v), recursive)
            for i, v in enumerate(items)
        ]
    return value


def _check_call(node: Any, key: str, overrides: Mapping[str, Any]) -> None:
    target = _get(node, "_target_")
    recursive = overrides.get("_recursive_", _get(node, "_recursive_"))
    recursive = recursive is not False
    partial = overrides.get("_partial_", _get(node, "_partial_")) is True
    args: dict[str, tuple[str, Any]] = {}
    for name in list(node.keys()):
        if name in _HYDRA_KEYS:
            continue
        value = _get(node, name)
        if value is not _MISSING:
            sub = _child_key(node, name, key, value)
            args[str(name)] = (sub, _plain(value, sub, recursive))
    for name, value in overrides.items():
        if name not in _HYDRA_KEYS:
            args[name] = (_join(key, name), _plain(value, _join(key, name), recursive))
    given = overrides.get("_args_", _get(node, "_args_") if "_args_" in node else ())
    positional = _plain(given, _join(key, "_args_"), recursive)
    fn = _locate(target)
    spec = _signature(fn) if fn is not None else None
    if spec is None:  # Hydra reports a target it cannot find; a callable without a signature
        return
    for name, (sub, value) in args.items():
        if name not in spec.keywords and not spec.var_keyword:
            close = difflib.get_close_matches(name, spec.keywords, n=3, cutoff=0.6)
            names = list(spec.keywords[:20]) + (["..."] if len(spec.keywords) > 20 else [])
            hint = f"did you mean {', '.join(close)}?" if close else f"it takes {', '.join(names)}"
            raise ConfigError(f"{sub}: {target} has no argument {name!r} ({hint})")
        if partial and value is None:
            continue  # a placeholder the partial's caller may fill in
        _raise_mismatch(sub, value, spec.hints.get(name, _UNRESOLVED))
    if isinstance(positional, list):
        if len(positional) > len(spec.positional) and not spec.var_positional:
            raise ConfigError(
                f"{_join(key, '_args_')}: {target} takes {len(spec.positional)} positional "
                f"arguments, got {len(positional)}"
            )
        for i, (name, value) in enumerate(zip(spec.positional, positional, strict=False)):
            _raise_mismatch(
                f"{_join(key, '_args_')}[{i}]", value, spec.hints.get(name, _UNRESOLVED)
            )


def _raise_mismatch(key: str, value: Any, annotation: Any) -> None:
    try:
        miss = _mismatch(value, annotation)
    except Exception:  # an annotation this checker does not understand: not checked
        return
    if miss is not None:
        shown = repr(miss.value)
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        raise ConfigError(
            f"{key}{miss.path}: expected {miss.expected}, got {shown} ({type(miss.value).__name__})"
        )


def _locate(target: Any) -> Any:
    if callable(target):
        return target
    if not isinstance(target, str):
        return None
    from hydra.utils import get_object

    try:
        return get_object(target)
    except Exception:  # Hydra raises its own error naming the target when it instantiates
        return None


def _signature(fn: Any) -> _Signature | None:
    try:
        return _cached_signature(fn)
    except TypeError:  # an unhashable callable
        return _read_signature(fn)


@functools.lru_cache(maxsize=512)
def _cached_signature(fn: Any) -> _Signature | None:
    return _read_signature(fn)


def _read_signature(fn: Any) -> _Signature | None:
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return None
    params = list(sig.parameters.values())
    kinds = inspect.Parameter
    return _Signature(
        keywords=tuple(
            p.name for p in params if p.kind in (kinds.POSITIONAL_OR_KEYWORD, kinds.KEYWORD_ONLY)
        ),
        positional=tuple(
            p.name for p in params if p.kind in (kinds.POSITIONAL_ONLY, kinds.POSITIONAL_OR_KEYWORD)
        ),
        var_keyword=any(p.kind is kinds.VAR_KEYWORD for p in params),
        var_positional=any(p.kind is kinds.VAR_POSITIONAL for p in params),
        hints=_hints(fn, sig),
    )


def _hints(fn: Any, sig: inspect.Signature) -> dict[str, Any]:
    """Parameter annotations, evaluated (``from __future__ import annotations`` leaves strings):
    all at once with ``typing.get_type_hints``, else one by one; ``_UNRESOLVED`` where not."""
    init = typing.cast(Any, fn).__init__ if isinstance(fn, type) else fn
    try:
        hints = typing.get_type_hints(init)
    except Exception:  # a name only imported under TYPE_CHECKING, a newer syntax, ...
        hints = {}
    namespace = getattr(inspect.unwrap(init), "__globals__", {})
    out: dict[str, Any] = {}
    for name, p in sig.parameters.items():
        if name in hints:
            out[name] = hints[name]
        elif isinstance(p.annotation, str):
            try:
                out[name] = eval(p.annotation, dict(namespace))
            except Exception:
                out[name] = _UNRESOLVED
        elif p.annotation is not inspect.Parameter.empty:
            out[name] = p.annotation
    return out


def _unalias(ann: Any) -> Any:
    if ann is None:
        return _NONE
    if typing.get_origin(ann) is typing.Annotated:
        return _unalias(typing.get_args(ann)[0])
    supertype = getattr(ann, "__supertype__", None)  # typing.NewType
    return _unalias(supertype) if supertype is not None else ann


def _kind(ann: Any) -> str:
    """``"checked"`` (the annotations ``check_config`` lists), ``"class"`` (another class) or
    ``"unknown"`` (``Any``, callables, type variables, unresolved, ...)."""
    ann = _unalias(ann)
    origin = typing.get_origin(ann)
    if ann in (_NONE, bool, int, float, str) or ann in _PATHS or origin is os.PathLike:
        return "checked"
    if origin in _UNIONS or origin is Literal:
        return "checked"
    if (origin if origin is not None else ann) in (*_SEQUENCES, *_MAPPINGS, *_ITERABLES):
        return "checked"
    if ann is Any:  # a class since Python 3.11
        return "unknown"
    if origin is None and isinstance(ann, type):
        import enum

        if issubclass(ann, enum.Enum) or getattr(ann, "_is_protocol", False):
            return "unknown"  # enums may be given by value; protocols have no isinstance
        return "class"
    return "unknown"


def _mismatch(value: Any, ann: Any, path: str = "") -> _Mismatch | None:
    """Why ``value`` does not fit ``ann`` (``None`` where it fits or ``ann`` is not checked)."""
    ann = _unalias(ann)
    if value is _BUILT or _kind(ann) != "checked":
        return None
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin in _UNIONS:
        return _union_mismatch(value, args, path)
    if origin is Literal:
        ok = any(type(value) is type(a) and value == a for a in args)
        return None if ok else _Mismatch(path, _describe(ann), value)
    if ann in (_NONE, bool, int, float, str) or ann in _PATHS or origin is os.PathLike:
        return None if _scalar_fits(value, ann) else _Mismatch(path, _describe(ann), value)
    container = origin if origin is not None else ann
    if container in _MAPPINGS:
        if not isinstance(value, Mapping):
            return _Mismatch(path, _describe(ann), value)
        if len(args) == 2:
            for k, v in value.items():
                miss = _mismatch(k, args[0], f"{path} (key {k!r})") or _mismatch(
                    v, args[1], _join(path, k) if path else f".{k}"
                )
                if miss is not None:
                    return miss
        return None
    if container in _ITERABLES and not isinstance(value, list | tuple):
        return None  # any other iterable (a str included) is left to the target
    if not isinstance(value, list | tuple):
        return _Mismatch(path, _describe(ann), value)
    element_types: list[Any]
    if container is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
        if args == ((),):
            args = ()
        if len(value) != len(args):
            return _Mismatch(path, _describe(ann), value)
        element_types = list(args)
    else:
        element_types = [args[0]] * len(value) if args else []
    for i, (item, item_ann) in enumerate(zip(value, element_types, strict=False)):
        miss = _mismatch(item, item_ann, f"{path}[{i}]")
        if miss is not None:
            return miss
    return None


def _scalar_fits(value: Any, ann: Any) -> bool:
    if ann is _NONE:
        return value is None
    if ann is bool:
        return isinstance(value, bool)
    if ann is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if ann is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if ann is str:
        return isinstance(value, str)
    return isinstance(value, str | os.PathLike)  # Path, PurePath, os.PathLike


def _union_mismatch(value: Any, members: tuple[Any, ...], path: str) -> _Mismatch | None:
    members = tuple(_unalias(m) for m in members)
    kinds = [_kind(m) for m in members]
    if "unknown" in kinds:
        return None
    checked = [m for m, k in zip(members, kinds, strict=True) if k == "checked"]
    classes = [m for m, k in zip(members, kinds, strict=True) if k == "class"]
    misses = []
    for m in checked:
        miss = _mismatch(value, m, path)
        if miss is None:
            return None
        misses.append(miss)
    if any(isinstance(value, c) for c in classes):
        return None
    # a class member takes what its constructor may convert (a dict, a list, ...); among
    # scalars only its instances, unless None is the only other choice (Optional[Class])
    if classes and (not isinstance(value, _SCALARS) or all(m is _NONE for m in checked)):
        return None
    deeper = [m for m in misses if m.path != path]  # the container fitted, an element did not
    if len(deeper) == 1:
        return deeper[0]
    return _Mismatch(path, _describe_union(members), value)


def _describe_union(members: tuple[Any, ...]) -> str:
    literals = [a for m in members if typing.get_origin(m) is Literal for a in typing.get_args(m)]
    parts = [_describe(m) for m in members if typing.get_origin(m) is not Literal]
    if literals:
        parts.insert(0, _describe(Literal[tuple(literals)]))
    none = [p for p in parts if p == "None"]
    return " or ".join(dict.fromkeys([p for p in parts if p != "None"] + none))


def _describe(ann: Any) -> str:
    """A reader's name for ``ann``: ``int or None``, ``list of float``, ``one of 'a', 'b'``."""
    ann = _unalias(ann)
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if ann is _NONE:
        return "None"
    if origin in _UNIONS:
        return _describe_union(args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if ann in _PATHS or origin is os.PathLike:
        return "a path (str)"

    def inner(a: Any) -> str:
        text = _describe(a)
        return f"({text})" if " or " in text else text

    container = origin if origin is not None else ann
    if container in _MAPPINGS:
        return "mapping" + (f" of {inner(args[0])} to {inner(args[1])}" if len(args) == 2 else "")
    if container in (*_SEQUENCES, *_ITERABLES):
        if container is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            return f"list of {len(args)} ({', '.join(_describe(a) for a in args)})"
        return "list" + (f" of {inner(args[0])}" if args else "")
    return getattr(ann, "__name__", str(ann))


register_resolvers()
