"""Deployment targets and the ``build_engine.sh`` each Jetson target gets.

TensorRT engines are specific to the device and the TensorRT version ("serialized engines are not
portable across platforms or TensorRT versions"), so an export ships ONNX files and a script that
builds the engines on the Jetson itself with ``trtexec``:

* TensorRT 8.5 (JetPack 5.1, Xavier) to 10.x (JetPack 6, Orin), weakly typed: FP32 and FP16
  engines from the FP32 ONNX (``--fp16``), INT8 from the QDQ ONNX (``--int8 --fp16``: explicit
  quantization; the layers kept float run in FP16). ``--stronglyTyped`` (TensorRT >= 10, target
  option ``strongly_typed``) builds each engine from the ONNX of its precision instead.
* TensorRT >= 11 (JetPack 7) is always strongly typed and has no precision flags: every engine is
  built from the ONNX file of its precision (FP16 ONNX, INT8 QDQ ONNX).
* DLA (``dla_core``): an extra FP16 engine on that DLA core with GPU fallback
  (``--useDLACore=N --allowGPUFallback``); DLA runs FP16/INT8 only, and TensorRT 8.x DLA takes
  no explicit (Q/DQ) INT8, so INT8 engines stay on the GPU.
"""

from __future__ import annotations

import shlex
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

__all__ = ["ENGINE_PRECISIONS", "PRECISIONS", "ExportTarget", "build_script"]

#: Every variant an export can write; ``int8_cpu`` is the onnxruntime-CPU INT8 file.
PRECISIONS: tuple[str, ...] = ("fp32", "fp16", "int8", "int8_cpu")
#: Variants TensorRT engines are built for.
ENGINE_PRECISIONS: tuple[str, ...] = ("fp32", "fp16", "int8")


@dataclass(frozen=True)
class ExportTarget:
    """Where an export is deployed (``conf/export/<name>.yaml``).

    Args:
        name: target name (``jetson_xavier``, ``jetson_orin``, ``cpu``).
        description: the device in words, for the manifest and the script.
        jetpack: JetPack release of the device (``None`` for no Jetson).
        tensorrt: TensorRT versions the target ships (first = the default one).
        precisions: variants to write, from ``PRECISIONS``.
        engine: whether the target runs TensorRT engines: then ``build_engine.sh`` is written
            and, where TensorRT and a CUDA GPU are present, the engines are built here too.
        dla_core: DLA core for an extra FP16 engine with GPU fallback, or ``None``.
        strongly_typed: build with ``--stronglyTyped`` on TensorRT 10.x as well (TensorRT 11 is
            always strongly typed).
        workspace_mb: builder workspace (``--memPoolSize=workspace:<MB>``).
    """

    name: str = "cpu"
    description: str = ""
    jetpack: str | None = None
    tensorrt: Sequence[str] = ()
    precisions: Sequence[str] = ("fp32", "int8", "int8_cpu")
    engine: bool = False
    dla_core: int | None = None
    strongly_typed: bool = False
    workspace_mb: int = 1024

    def __post_init__(self) -> None:
        object.__setattr__(self, "tensorrt", tuple(str(v) for v in self.tensorrt))
        object.__setattr__(self, "precisions", tuple(self.precisions))
        unknown = [p for p in self.precisions if p not in PRECISIONS]
        if unknown or "fp32" not in self.precisions:
            raise ValueError(
                f"export.precisions={list(self.precisions)}: must include fp32 and use only "
                f"{PRECISIONS} (unknown: {unknown})"
            )
        if self.dla_core is not None and self.dla_core not in (0, 1):
            raise ValueError(f"export.dla_core must be 0, 1 or null, got {self.dla_core!r}")
        if self.workspace_mb < 1:
            raise ValueError(f"export.workspace_mb must be >= 1, got {self.workspace_mb}")

    @property
    def engine_precisions(self) -> list[str]:
        """The precisions engines are built at (those of ``ENGINE_PRECISIONS`` exported)."""
        return [p for p in ENGINE_PRECISIONS if p in self.precisions]

    def to_dict(self) -> dict[str, object]:
        """Plain values for the manifest."""
        return {
            "name": self.name,
            "description": self.description,
            "jetpack": self.jetpack,
            "tensorrt": list(self.tensorrt),
            "precisions": list(self.precisions),
            "engine": self.engine,
            "dla_core": self.dla_core,
            "strongly_typed": self.strongly_typed,
            "workspace_mb": self.workspace_mb,
        }


def _cmd(*args: str) -> str:
    return "build " + " ".join(shlex.quote(a) for a in args)


def build_script(target: ExportTarget, files: Mapping[str, str], header: Sequence[str] = ()) -> str:
    """The text of ``build_engine.sh`` for ``target``.

    Args:
        target: a target with ``engine=True``.
        files: precision -> ONNX file name beside the script (``fp32`` required; ``fp16`` and
            ``int8`` where exported).
        header: extra comment lines (checkpoint hash, inputs) for the top of the script.

    The script builds ``model_<precision>.plan`` (and ``model_fp16_dla<N>.plan``) beside itself,
    picking the commands by the TensorRT version it finds (``TRT_VERSION`` overrides the
    detection; ``TRTEXEC`` the binary).
    """
    if not target.engine:
        raise ValueError(f"export target {target.name!r} runs no TensorRT engine (engine=false)")
    if "fp32" not in files:
        raise ValueError("build_script needs the fp32 ONNX file")
    precisions = [p for p in target.engine_precisions if p in files]
    ws = f"--memPoolSize=workspace:{target.workspace_mb}"
    versions = ", ".join(target.tensorrt) or "any"
    lines = [
        "#!/usr/bin/env bash",
        f"# Build the TensorRT engines of this export for {target.name}"
        + (f": {target.description}" if target.description else "")
        + ".",
        f"# JetPack {target.jetpack or '-'}, TensorRT {versions}. Engines are specific to the "
        "device and the TensorRT",
        "# version: run this script on the Jetson itself, beside the ONNX files.",
        *(f"# {h}" for h in header),
        "set -euo pipefail",
        'cd "$(dirname "$0")"',
        'TRTEXEC="${TRTEXEC:-$(command -v trtexec || echo /usr/src/tensorrt/bin/trtexec)}"',
        "detect_trt() {",
        "  python3 -c 'import tensorrt; print(tensorrt.__version__)' 2>/dev/null \\",
        "    || dpkg-query -W -f='${Version}' libnvinfer-bin 2>/dev/null \\",
        "    || echo unknown",
        "}",
        'TRT_VERSION="${TRT_VERSION:-$(detect_trt)}"',
        'TRT_MAJOR="${TRT_VERSION%%.*}"',
        'if ! [[ "$TRT_MAJOR" =~ ^[0-9]+$ ]]; then',
        "  echo \"cannot tell the TensorRT version (got '$TRT_VERSION'); set TRT_VERSION=8.5 or"
        ' similar" >&2',
        "  exit 2",
        "fi",
        'echo "TensorRT $TRT_VERSION, trtexec: $TRTEXEC"',
        "build() {",
        '  echo "+ $TRTEXEC $*"',
        '  "$TRTEXEC" "$@"',
        "}",
    ]
    if target.tensorrt:
        majors = sorted({v.split(".")[0] for v in target.tensorrt})
        lines += [
            f'case "$TRT_MAJOR" in {"|".join(majors)}) ;; *)',
            f'  echo "warning: {target.name} ships TensorRT {versions}; found $TRT_VERSION" >&2 ;;',
            "esac",
        ]

    def engine(p: str) -> str:
        return f"--saveEngine=model_{p}.plan"

    typed = [
        _cmd(f"--onnx={files[p]}", engine(p), ws) + (" --stronglyTyped" if p != "fp32" else "")
        for p in precisions
    ]
    typed11 = [_cmd(f"--onnx={files[p]}", engine(p), ws) for p in precisions]
    weak = []
    for p in precisions:
        if p == "fp32":
            weak.append(_cmd(f"--onnx={files['fp32']}", engine(p), ws))
        elif p == "fp16":
            weak.append(_cmd(f"--onnx={files['fp32']}", engine(p), ws, "--fp16"))
        else:  # explicit quantization: the QDQ file, INT8 enabled, float layers in FP16
            weak.append(_cmd(f"--onnx={files['int8']}", engine(p), ws, "--int8", "--fp16"))
    if target.dla_core is not None and "fp16" in precisions:
        dla = [
            f"--useDLACore={target.dla_core}",
            "--allowGPUFallback",
        ]
        weak.append(
            _cmd(
                f"--onnx={files['fp32']}",
                f"--saveEngine=model_fp16_dla{target.dla_core}.plan",
                ws,
                "--fp16",
                *dla,
            )
        )
        typed.append(
            _cmd(
                f"--onnx={files['fp16']}",
                f"--saveEngine=model_fp16_dla{target.dla_core}.plan",
                ws,
                "--stronglyTyped",
                *dla,
            )
        )
    lines += [
        "if (( TRT_MAJOR >= 11 )); then",
        "  # TensorRT 11: strongly typed only, no precision flags; each engine from its own ONNX.",
        *(f"  {c}" for c in typed11),
        'elif (( TRT_MAJOR >= 10 )) && [[ "${STRONGLY_TYPED:-'
        + ("1" if target.strongly_typed else "0")
        + '}" == 1 ]]; then',
        "  # TensorRT 10 strongly typed (STRONGLY_TYPED=1): precision from the ONNX files.",
        *(f"  {c}" for c in typed),
        "else",
        "  # TensorRT 8.5-10.x weakly typed: FP16 from the FP32 file, INT8 from the QDQ file.",
        *(f"  {c}" for c in weak),
        "fi",
        "echo \"engines written: $(ls -1 ./*.plan | tr '\\n' ' ')\"",
    ]
    return "\n".join(lines) + "\n"
