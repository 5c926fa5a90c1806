"""ONNX files of the deployable graph: export, checks, FP16 conversion, reading the I/O back.

Exporter choice. ``torch.onnx.export`` has two exporters. The default here is the TorchScript
one (``dynamo=False``): for this network (convolutions, max-pool, transposed convolutions,
concatenations, products, a max-reduction) it traces exactly, writes opset 17 at IR version 8
natively (what TensorRT 8.5 on a JetPack 5 Xavier parses), folds batch norm into the
convolutions, always writes one self-contained file and needs no extra package. PyTorch marks it
deprecated; ``exporter="dynamo"`` selects the ``torch.export`` path instead (it needs the
``onnxscript`` package, writes a newer IR that is lowered to ``ir_version`` afterwards, and is
asked for a single file with ``external_data=False``). Both give the same outputs to 1e-4.

Output owners. Graph outputs are named ``<task>_<key>``; since task names may hold underscores
(``bev_semseg_logits``), the file also records each output's task and key in its metadata
(``bevmtl_outputs``), which ``read_io`` reads back (the FP16 and INT8 files keep it).
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from bevmtl.errors import BEVMTLError
from bevmtl.export.graph import DeployableGraph, GraphIO, TensorSpec
from bevmtl.fileio import atomic_path

__all__ = [
    "EXPORTERS",
    "ExportError",
    "check_onnx",
    "convert_fp16",
    "export_onnx",
    "min_ir_version",
    "read_io",
    "with_owners",
]

EXPORTERS: tuple[str, ...] = ("torchscript", "dynamo")

_ELEM_TYPES = {1: "float32", 10: "float16", 3: "int8", 2: "uint8", 7: "int64", 6: "int32"}

#: ONNX ``metadata_props`` key of the outputs' owners: JSON ``{output name: [task, key]}``.
OWNERS_KEY = "bevmtl_outputs"


def with_owners(io: GraphIO, known: GraphIO) -> GraphIO:
    """``io`` with each output's ``task``/``key`` taken from the same-named output of ``known``
    (outputs ``known`` does not name keep theirs)."""
    owners = {s.name: (s.task, s.key) for s in known.outputs if s.task is not None}
    outputs = tuple(
        replace(s, task=owners[s.name][0], key=owners[s.name][1]) if s.name in owners else s
        for s in io.outputs
    )
    return GraphIO(io.inputs, outputs)


class ExportError(BEVMTLError):
    """An export setting or an exported file that is not what deployment needs."""


def min_ir_version(opset: int) -> int:
    """The lowest ONNX IR version that can hold a model of the default-domain ``opset``."""
    from onnx import helper

    for _release, ir, ai_onnx, *_ in helper.VERSION_TABLE:
        if ai_onnx >= opset:
            return int(ir)
    raise ExportError(f"opset={opset} is newer than the installed onnx package knows")


def export_onnx(
    graph: DeployableGraph,
    path: str | os.PathLike[str],
    opset: int = 17,
    ir_version: int | None = 8,
    exporter: str = "torchscript",
) -> GraphIO:
    """Export ``graph`` to one self-contained ONNX file (static shapes, batch 1), atomically.

    Args:
        graph: the deployable graph (inputs ``bev_t0..`` ``(1, C, H, W)``, outputs
            ``<task>_<key>``).
        path: the ``.onnx`` file to write.
        opset: default-domain opset (17: TensorRT 8.5/8.6 parse up to 17).
        ir_version: IR version written into the file (``None``: what the exporter wrote); it
            must be at least what ``opset`` needs (``min_ir_version``: 8 for opset 17).
        exporter: ``"torchscript"`` or ``"dynamo"`` (see the module docstring).

    Returns:
        The graph's inputs and outputs as read back from the file.

    Raises:
        ExportError: an unknown exporter, an IR version too old for the opset, or a file that
            fails ``onnx.checker``.
    """
    import onnx

    if exporter not in EXPORTERS:
        raise ExportError(f"exporter={exporter!r}: expected one of {EXPORTERS}")
    if ir_version is not None and ir_version < min_ir_version(opset):
        raise ExportError(
            f"ir_version={ir_version} cannot hold opset {opset} (needs >= {min_ir_version(opset)})"
        )
    graph.eval()
    args = graph.example_inputs()
    names: dict[str, Any] = {
        "input_names": graph.io.input_names,
        "output_names": graph.io.output_names,
    }
    final = Path(path)
    with atomic_path(final, suffix=".onnx") as tmp, torch.no_grad(), warnings.catch_warnings():
        # The shape checks in the heads run once while tracing; with static shapes that is right.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message=r".*(legacy TorchScript|will be removed).*")
        if exporter == "torchscript":
            torch.onnx.export(graph, args, str(tmp), dynamo=False, opset_version=opset, **names)
        else:
            try:
                import onnxscript  # noqa: F401
            except ImportError as err:
                raise ExportError(
                    "exporter='dynamo' needs the onnxscript package (pip install onnxscript)"
                ) from err
            torch.onnx.export(
                graph,
                args,
                str(tmp),
                dynamo=True,
                opset_version=opset,
                external_data=False,
                optimize=True,
                **names,
            )
        model = onnx.load(str(tmp), load_external_data=False)
        _single_file(model, final)
        if ir_version is not None:
            model.ir_version = int(ir_version)
        model.producer_name = "bevmtl"
        owners = {s.name: [s.task, s.key] for s in graph.io.outputs}
        onnx.helper.set_model_props(model, {OWNERS_KEY: json.dumps(owners)})
        onnx.save_model(model, str(tmp))
        check_onnx(tmp, name=final)
    return with_owners(read_io(final), graph.io)


def _single_file(model: Any, path: Path) -> None:
    from onnx import TensorProto

    external = [t.name for t in model.graph.initializer if t.data_location == TensorProto.EXTERNAL]
    if external:
        raise ExportError(f"{path}: weights stored outside the file: {external[:3]}")


def check_onnx(path: str | os.PathLike[str], name: str | os.PathLike[str] | None = None) -> None:
    """``onnx.checker.check_model(full_check=True)`` (with shape inference) or ``ExportError``."""
    import onnx

    try:
        onnx.checker.check_model(str(path), full_check=True)
    except onnx.checker.ValidationError as err:
        raise ExportError(f"{name or path}: onnx.checker failed: {err}") from err


def read_io(path: str | os.PathLike[str]) -> GraphIO:
    """Inputs and outputs (names, static shapes, element types) of an ONNX file.

    Output specs get ``task``/``key`` from the file's ``bevmtl_outputs`` record, or else by
    splitting their ``<task>_<key>`` names at the first underscore.

    Raises:
        ExportError: a missing file or a dynamic dimension.
    """
    import onnx

    p = Path(path)
    if not p.is_file():
        raise ExportError(f"{p}: ONNX file not found")
    model = onnx.load(str(p), load_external_data=False)
    init = {t.name for t in model.graph.initializer}
    owners = _owners(model)

    def spec(value: Any, output: bool) -> TensorSpec:
        t = value.type.tensor_type
        dims = []
        for d in t.shape.dim:
            if not d.HasField("dim_value"):
                raise ExportError(f"{p}: {value.name} has a dynamic dimension ({d.dim_param!r})")
            dims.append(int(d.dim_value))
        dtype = _ELEM_TYPES.get(int(t.elem_type), str(t.elem_type))
        task = key = None
        if output and value.name in owners:
            task, key = owners[value.name]
        elif output and "_" in value.name:  # a file without the record: <task>_<key>
            task, key = value.name.split("_", 1)
        return TensorSpec(value.name, tuple(dims), dtype, task, key)

    inputs = tuple(spec(v, False) for v in model.graph.input if v.name not in init)
    outputs = tuple(spec(v, True) for v in model.graph.output)
    return GraphIO(inputs, outputs)


def _owners(model: Any) -> dict[str, tuple[str, str]]:
    """``{output name: (task, key)}`` from the file's ``bevmtl_outputs`` record (or ``{}``)."""
    for prop in model.metadata_props:
        if prop.key != OWNERS_KEY:
            continue
        try:
            record = json.loads(prop.value)
            return {str(n): (str(t), str(k)) for n, (t, k) in record.items()}
        except (ValueError, TypeError, AttributeError):
            return {}
    return {}


def convert_fp16(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> GraphIO:
    """Write an FP16 copy of the FP32 ONNX ``src`` to ``dst`` (weights and activations float16,
    inputs and outputs kept float32 with casts at the boundary), atomically.

    This is the file a strongly typed TensorRT (``--stronglyTyped``; TensorRT 11 has no
    precision flags) builds an FP16 engine from; a weakly typed TensorRT builds FP16 from the
    FP32 file with ``--fp16`` instead.
    """
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = onnx.load(str(src))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "the model is not float16-clean" notes on tiny values
        half = convert_float_to_float16(model, keep_io_types=True)
    _topological_sort(half.graph)  # the converter appends its input casts at the end
    half.ir_version = model.ir_version
    half.producer_name = model.producer_name
    final = Path(dst)
    with atomic_path(final, suffix=".onnx") as tmp:
        onnx.save_model(half, str(tmp))
        check_onnx(tmp, name=final)
    return read_io(final)


def _topological_sort(graph: Any) -> None:
    """Reorder ``graph.node`` in place so that every node follows the producers of its inputs."""
    available = {i.name for i in graph.input} | {t.name for t in graph.initializer} | {""}
    pending = list(graph.node)
    ordered = []
    while pending:
        ready = [n for n in pending if all(i in available for i in n.input)]
        if not ready:
            raise ExportError(f"graph has a cycle or a missing input near node {pending[0].name}")
        for n in ready:
            available.update(n.output)
        ordered += ready
        pending = [n for n in pending if all(n is not r for r in ready)]
    del graph.node[:]
    graph.node.extend(ordered)
