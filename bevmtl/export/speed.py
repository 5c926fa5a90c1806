"""Where a model's CPU time goes: achieved GMAC/s per variant against a one-thread SGEMM run in
the same process, and a per-layer profile of the onnxruntime graph.

The roofline here is the simplest one that means something on a CPU: a large square float32
matrix product (``torch.mm``, ``n x n``, one thread) is what the machine's vector units reach on
dense work; a convolution network at ``ratio`` 1.0 would run as fast as that. Narrow layers
(few channels at full resolution) fall far below it, because each input value loaded feeds
only a few multiply-adds; the per-layer profile shows which layers those are.

``variant_timings`` times one model several ways on the same inputs (PyTorch NCHW,
channels-last, bfloat16 autocast; onnxruntime FP32 and INT8 from ``bevmtl.export``), each with
its GMAC/s and ratio. ``layer_profile`` runs onnxruntime's profiler on one ONNX file and returns
one row per kernel: its time, its MACs (from the kernel's own weight and output shapes, so fused
and quantized nodes count right) and its GMAC/s.
"""

from __future__ import annotations

import copy
import json
import os
import statistics
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from bevmtl.errors import BEVMTLError
from bevmtl.timing import time_call

if TYPE_CHECKING:
    from bevmtl.models.multitask import MultiTaskModel

__all__ = [
    "LayerRow",
    "VariantTiming",
    "bf16_native",
    "device_timings",
    "format_layers",
    "format_variants",
    "layer_profile",
    "sgemm_gmacs",
    "variant_timings",
]

_CONV_OPS = ("Conv", "FusedConv", "QLinearConv", "ConvTranspose", "NchwcConv")


@dataclass(frozen=True)
class VariantTiming:
    """One way of running the model, timed at batch 1.

    Attributes:
        name: e.g. ``"onnxruntime int8_cpu"``.
        median_ms, p90_ms: wall time per inference (milliseconds).
        gmacs: achieved GMAC/s (the model's MACs over the median time).
        ratio: ``gmacs`` over the one-thread SGEMM's GMAC/s.
        note: why a variant was skipped, or what it is.
    """

    name: str
    median_ms: float
    p90_ms: float
    gmacs: float
    ratio: float
    note: str = ""


@dataclass(frozen=True)
class LayerRow:
    """One kernel of an onnxruntime profile (median over the profiled runs).

    Attributes:
        name: the node's name in the optimised graph (its module path, as the exporter named it).
        op: the kernel (``Conv`` fused with its ReLU, ``QLinearConv``, ``Concat``, ...).
        ms: median time per run (milliseconds).
        macs: multiply-accumulates per run (0 for kernels that do no MACs).
        gmacs: achieved GMAC/s (``nan`` without MACs).
    """

    name: str
    op: str
    ms: float
    macs: int
    gmacs: float


def sgemm_gmacs(n: int = 1024, repeat: int = 5, threads: int = 1) -> float:
    """GMAC/s of an ``n x n`` float32 matrix product (``torch.mm``) on ``threads`` threads.

    The best of ``repeat`` runs: the machine's attainable dense rate, against which a network's
    rate is a ratio. 1024 is large enough to sit at the plateau and small enough to fit in L2/L3.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        a = torch.rand(n, n, generator=gen)
        b = torch.rand(n, n, generator=gen)
        for _ in range(2):
            torch.mm(a, b)
        best = float("inf")
        for _ in range(repeat):
            t0 = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - t0)
    finally:
        torch.set_num_threads(before)
    return n**3 / best / 1e9


def bf16_native() -> bool:
    """Whether this CPU has bfloat16 matrix instructions (AVX512-BF16 or AMX) for oneDNN.

    Without them PyTorch emulates bfloat16 arithmetic and autocast is slower than float32.
    """
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)
    if check is None:
        return False
    try:
        if not bool(check()):
            return False
    except RuntimeError:
        return False
    try:  # supported means "runs", not "fast": native needs the avx512_bf16 or amx flags
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return True
    return any(f in flags for f in ("avx512_bf16", "amx_bf16"))


def _timing(
    name: str, stats: tuple[float, float], macs: int, sgemm: float, note: str = ""
) -> VariantTiming:
    med, p90 = stats
    gmacs = macs / (med * 1e-3) / 1e9 if med > 0 else float("nan")
    return VariantTiming(name, med, p90, gmacs, gmacs / sgemm, note)


def variant_timings(
    model: MultiTaskModel,
    frame_shape: Sequence[int],
    macs: int,
    sgemm: float,
    calibration: Sequence[np.ndarray] | None,
    threads: int = 1,
    repeat: int = 10,
    onnx_dir: str | os.PathLike[str] | None = None,
    with_onnx: bool = True,
) -> list[VariantTiming]:
    """Time a ``MultiTaskModel`` (batch 1, ``frame_shape = (T, C, H, W)``) several ways.

    PyTorch: NCHW float32, channels-last float32, channels-last with bfloat16 autocast (its
    note says whether the CPU has native bfloat16). onnxruntime (``with_onnx``): the FP32 export
    and, given ``calibration`` windows ``(1, T, C, H, W)``, the INT8 QDQ files ``int8``
    (symmetric int8 activations, TensorRT's form) and ``int8_cpu`` (uint8 activations, the
    CPU's fast form), written to ``onnx_dir`` (a temporary folder when ``None``; the files of a
    given folder are kept for ``layer_profile``).
    """
    from bevmtl.export.graph import DeployableGraph

    t, c, h, w = (int(v) for v in frame_shape)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    batch = {"bev": torch.rand(1, t, c, h, w, generator=torch.Generator().manual_seed(0))}
    rows = []
    try:
        model = model.eval()
        with torch.no_grad():
            rows.append(
                _timing("pytorch fp32 NCHW", time_call(lambda: model(batch), repeat), macs, sgemm)
            )
            cl = copy.deepcopy(model).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
            rows.append(
                _timing(
                    "pytorch fp32 channels-last", time_call(lambda: cl(batch), repeat), macs, sgemm
                )
            )

            def bf16() -> object:
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return cl(batch)

            native = bf16_native()
            rows.append(
                _timing(
                    "pytorch bf16 autocast, channels-last",
                    time_call(bf16, repeat),
                    macs,
                    sgemm,
                    "native bf16" if native else "no AVX512-BF16/AMX here: bf16 is emulated",
                )
            )
    finally:
        torch.set_num_threads(before)
    if not with_onnx:
        return rows
    graph = DeployableGraph(model, (t, c, h, w))
    with tempfile.TemporaryDirectory(prefix="bevmtl-speed-") as tmp:
        folder = Path(onnx_dir) if onnx_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for name, path in onnx_files(graph, folder, calibration).items():
            session = ort_session(path, threads)
            feeds = graph_feeds(session, batch["bev"].numpy())

            def run(s: Any = session, f: dict[str, np.ndarray] = feeds) -> object:
                return s.run(None, f)

            rows.append(_timing(f"onnxruntime {name}", time_call(run, repeat), macs, sgemm))
    return rows


def onnx_files(
    graph: Any, folder: Path, calibration: Sequence[np.ndarray] | None
) -> dict[str, Path]:
    """Write ``fp32`` and (with calibration windows) ``int8``/``int8_cpu`` ONNX files of a
    ``DeployableGraph`` into ``folder``; returns precision -> path."""
    from bevmtl.export.onnx import export_onnx
    from bevmtl.export.quantize import quantize_int8

    files = {"fp32": folder / "model_fp32.onnx"}
    io = export_onnx(graph, files["fp32"])
    for kind in ("int8", "int8_cpu") if calibration else ():
        files[kind] = folder / f"model_{kind}.onnx"
        quantize_int8(
            files["fp32"],
            files[kind],
            list(calibration or ()),
            io,
            symmetric_activations=kind == "int8",
            source="bench calibration windows",
        )
    return files


def ort_session(path: str | os.PathLike[str], threads: int, profile: str | None = None) -> Any:
    """An onnxruntime CPU session: ``threads`` intra-op threads, no spinning between calls."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if profile is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def graph_feeds(session: Any, window: np.ndarray) -> dict[str, np.ndarray]:
    """The exported graph's inputs ``bev_t0..`` ``(1, C, H, W)`` from a window
    ``(1, T, C, H, W)``."""
    names = [i.name for i in session.get_inputs()]
    return {n: np.ascontiguousarray(window[:, k], dtype=np.float32) for k, n in enumerate(names)}


def _graph_macs(path: str | os.PathLike[str]) -> dict[str, int]:
    """MACs of every ``Conv``/``ConvTranspose`` of an ONNX file, by the node's module path
    (the node name without its last segment: ``/joint.1/joint.1.0/joint.1.0.0/Conv`` ->
    ``/joint.1/joint.1.0/joint.1.0.0``), by its output tensor, and by the output tensor of a
    ReLU right after it (onnxruntime names a fused kernel by either).
    ``Conv``: output cells x weight elements ``N * H_out * W_out * C_out * C_in/g * kh * kw``;
    ``ConvTranspose``: input cells x weight elements. Shapes come from ONNX shape inference and
    the weight initialisers (a QDQ file's weights sit behind a DequantizeLinear: followed).
    """
    import onnx

    model = onnx.shape_inference.infer_shapes(onnx.load(str(path)))
    g = model.graph
    dims = {i.name: list(i.dims) for i in g.initializer}
    shapes = {
        v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in (*g.value_info, *g.input, *g.output)
    }
    producer = {o: n for n in g.node for o in n.output}
    out: dict[str, int] = {}
    for node in g.node:
        if node.op_type not in ("Conv", "ConvTranspose"):
            continue
        w = node.input[1]
        while w not in dims and w in producer and producer[w].op_type == "DequantizeLinear":
            w = producer[w].input[0]
        cells = shapes.get(node.output[0] if node.op_type == "Conv" else node.input[0])
        if w not in dims or not cells or len(cells) < 4 or not all(cells):
            continue
        macs = int(cells[0] * np.prod(cells[2:]) * np.prod(dims[w]))
        out[node.name.rsplit("/", 1)[0]] = macs
        out[node.output[0]] = macs  # a fused kernel may be named by its output tensor
    for node in g.node:  # ... or by the output of the ReLU fused into it
        if node.op_type == "Relu" and node.input[0] in out:
            out[node.output[0]] = out[node.input[0]]
    return out


def _lookup_macs(name: str, macs: Mapping[str, int]) -> int:
    """The MACs of a profiled kernel: its own module path (``.../blocks.0.0.0/Conv_token_50``),
    or the one convolution beside the op it was fused into (``.../blocks.0.0.2/Relu_output``:
    the ReLU's ConvBNReLU holds exactly one convolution)."""
    tensor = name.removesuffix("_nchwc")
    if tensor in macs:  # e.g. ".../Relu_output_0_nchwc", "motion_logits_nchwc"
        return macs[tensor]
    module = name.rsplit("/", 1)[0]
    if module in macs:
        return macs[module]
    parent = module.rsplit("/", 1)[0]
    siblings = [v for k, v in macs.items() if k.rsplit("/", 1)[0] == parent]
    return siblings[0] if len(siblings) == 1 else 0


def layer_profile(
    path: str | os.PathLike[str], window: np.ndarray, threads: int = 1, runs: int = 5
) -> list[LayerRow]:
    """Per-kernel time and GMAC/s of the ONNX file ``path`` under onnxruntime's profiler.

    ``window`` is one input ``(1, T, C, H, W)``; the first run is dropped (warm-up), the rest
    give each kernel's median. Rows come sorted by time, slowest first.
    """
    graph_macs = _graph_macs(path)
    with tempfile.TemporaryDirectory(prefix="bevmtl-profile-") as tmp:
        session = ort_session(path, threads, profile=str(Path(tmp) / "ort"))
        feeds = graph_feeds(session, window)
        for _ in range(runs + 1):
            session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    times: dict[str, list[float]] = {}
    info: dict[str, tuple[str, int]] = {}
    for ev in events:
        if ev.get("cat") != "Node" or not ev.get("name", "").endswith("_kernel_time"):
            continue
        name = ev["name"][: -len("_kernel_time")]
        op = ev.get("args", {}).get("op_name", "?")
        times.setdefault(name, []).append(float(ev["dur"]) / 1e3)
        info[name] = (op, _lookup_macs(name, graph_macs) if op in _CONV_OPS else 0)
    rows = []
    for name, samples in times.items():
        ms = statistics.median(samples[1:] or samples)
        op, macs = info[name]
        gmacs = macs / (ms * 1e-3) / 1e9 if macs and ms > 0 else float("nan")
        rows.append(LayerRow(name, op, ms, macs, gmacs))
    rows.sort(key=lambda r: -r.ms)
    return rows


def format_variants(rows: Sequence[VariantTiming], macs: int, sgemm: float) -> str:
    """A markdown table of ``variant_timings`` rows."""
    lines = [
        f"{macs / 1e9:.2f} GMAC per inference; one-thread SGEMM {sgemm:.1f} GMAC/s",
        "",
        "| variant | median ms | p90 ms | GMAC/s | / SGEMM | note |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r.name} | {r.median_ms:.1f} | {r.p90_ms:.1f} | {r.gmacs:.1f} | {r.ratio:.2f} "
        f"| {r.note} |"
        for r in rows
    ]
    return "\n".join(lines)


def _short(name: str) -> str:
    """A profiled node's module, readable: ``/model/motion/_head/encoders.1/blocks.0/blocks.0.0/
    blocks.0.0.2/Relu_output_0_nchwc`` -> ``motion/encoders.1/blocks.0.0``: the wrappers
    (``model``, ``_head``, ``head``) dropped, then the task or top module, the next module and
    the module holding the kernel."""
    parts = [p for p in name.strip("/").split("/")[:-1] if p not in ("model", "_head", "head")]
    if len(parts) <= 3:
        return "/".join(parts) if parts else name.strip("/")
    return f"{parts[0]}/{parts[1]}/{parts[-2]}"


def format_layers(rows: Sequence[LayerRow], top: int, sgemm: float) -> str:
    """Two markdown tables: the ``top`` kernels by time, and the ``top`` slowest per MAC among
    the convolutions that take at least 1 % of the time; each row with its share of the total."""
    total = sum(r.ms for r in rows) or 1.0
    by_op: dict[str, float] = {}
    for r in rows:
        by_op[r.op] = by_op.get(r.op, 0.0) + r.ms
    lines = [
        f"kernels: {total:.1f} ms in all; by op: "
        + ", ".join(f"{op} {ms:.1f}" for op, ms in sorted(by_op.items(), key=lambda x: -x[1])[:6]),
        "",
        "| by time | op | ms | share | MMAC | GMAC/s | / SGEMM |",
        "|---|---|---|---|---|---|---|",
    ]

    def row(r: LayerRow) -> str:
        rate = "" if np.isnan(r.gmacs) else f"{r.gmacs:.1f} | {r.gmacs / sgemm:.2f}"
        return (
            f"| {_short(r.name)} | {r.op} | {r.ms:.2f} | {r.ms / total:.1%} | "
            f"{r.macs / 1e6:.0f} | {rate or ' | '} |"
        )

    lines += [row(r) for r in rows[:top]]
    convs = [r for r in rows if r.macs and r.ms >= 0.01 * total]
    convs.sort(key=lambda r: r.gmacs)
    lines += [
        "",
        "| slowest per MAC | op | ms | share | MMAC | GMAC/s | / SGEMM |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [row(r) for r in convs[:top]]
    return "\n".join(lines)


def device_timings(
    model: MultiTaskModel,
    frame_shape: Sequence[int],
    macs: int,
    device: str = "cuda",
    repeat: int = 50,
    onnx_dir: str | os.PathLike[str] | None = None,
    engines: bool = True,
) -> list[VariantTiming]:
    """Batch-1 latency of a ``MultiTaskModel`` on ``device``: PyTorch FP32 and FP16 (the model
    cast to half), and, where TensorRT and a CUDA GPU are present (``engines``), FP32 and FP16
    engines built from the model's ONNX export (written to ``onnx_dir`` or a temporary folder).

    Timing synchronises the device around every call, so each figure is the wall time of one
    inference from host inputs already on the device to outputs ready on it. ``ratio`` is 0
    (no SGEMM reference on a GPU); ``gmacs`` is the achieved rate.
    """
    from bevmtl.export.graph import DeployableGraph
    from bevmtl.export.tensorrt import TensorRTBackend, build_engine, tensorrt_status

    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise BEVMTLError(
            "device=cuda but torch sees no CUDA GPU (torch.cuda.is_available() is False)"
        )
    t, c, h, w = (int(v) for v in frame_shape)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    rows = []
    base = copy.deepcopy(model).eval().to(dev)
    for name, dtype in (("fp32", torch.float32), ("fp16", torch.float16)):
        if dtype == torch.float16 and dev.type != "cuda":
            rows.append(VariantTiming(f"pytorch {name} ({device})", 0, 0, 0, 0, "CUDA only"))
            continue
        net = base if dtype == torch.float32 else copy.deepcopy(base).half()
        batch = {"bev": torch.rand(1, t, c, h, w, device=dev, dtype=dtype)}

        def call(net: Any = net, batch: dict[str, Tensor] = batch) -> object:
            with torch.no_grad():
                out = net(batch)
            sync()
            return out

        med, p90 = time_call(call, repeat, warmup=5)
        rows.append(
            VariantTiming(f"pytorch {name} ({device})", med, p90, macs / (med * 1e-3) / 1e9, 0.0)
        )
    ok, why = tensorrt_status()
    if not engines or not ok:
        rows.append(VariantTiming("tensorrt", 0, 0, 0, 0, f"skipped: {why}" if engines else ""))
        return rows
    graph = DeployableGraph(copy.deepcopy(model).cpu(), (t, c, h, w))
    with tempfile.TemporaryDirectory(prefix="bevmtl-gpu-") as tmp:
        folder = Path(onnx_dir) if onnx_dir is not None else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        fp32 = onnx_files(graph, folder, None)["fp32"]
        frames = np.random.default_rng(0).random((t, c, h, w), dtype=np.float32)
        for precision in ("fp32", "fp16"):
            plan = build_engine(fp32, folder / f"model_{precision}.plan", precision)
            backend = TensorRTBackend(plan, fp32, precision=precision)

            def engine(b: Any = backend) -> object:
                return b.run(frames)

            med, p90 = time_call(engine, repeat, warmup=5)
            rows.append(
                VariantTiming(
                    f"tensorrt {precision}",
                    med,
                    p90,
                    macs / (med * 1e-3) / 1e9,
                    0.0,
                    "host frames in, host outputs out",
                )
            )
    return rows
