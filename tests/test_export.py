"""The export hook: ONNX + parity, FP16 and INT8 QDQ variants, manifest, build scripts, the
callback, TensorRT where it exists, and the errors bad input gets.

One tiny LiMoSeg model is fitted once per session on the tiny synthetic dataset (training and
validation windows, so that its validation IoU is far from 0 and 1 and the INT8 comparison
means something), saved as a bevmtl checkpoint (conftest's ``tiny_ckpt``), and exported once
per module through ``bevmtl-export``'s Hydra config.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
import torch
from conftest import TINY_TRAIN
from onnx import numpy_helper

from bevmtl.export.manifest import read_manifest, sha256_file

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def exported(
    tiny_root: Path, tiny_ckpt: Path, export_cfg: Any, tmp_path_factory: pytest.TempPathFactory
) -> Any:
    """``bevmtl-export`` of the tiny model for the Orin target with every precision."""
    from bevmtl.cli.export import run_export

    out = tmp_path_factory.mktemp("export")
    cfg = export_cfg(
        tiny_root,
        tiny_ckpt,
        out,
        "export=jetson_orin",
        "export.precisions=[fp32,fp16,int8,int8_cpu]",
    )
    return run_export(cfg)


def _val_windows(datamodule: Any) -> list[dict[str, Any]]:
    """Every validation window, labelled as the export labels them: its data config is the
    synthetic default's, whose evaluation ignores the movers of windows without a past."""
    from bevmtl.cli.common import compose_config

    datamodule.unseen_motion_splits = tuple(
        compose_config("export", ["ckpt_path=x"]).data.unseen_motion_splits
    )
    ds = datamodule.dataset("val")
    return [ds[i] for i in range(len(ds))]


def test_fp32_onnx_matches_pytorch_on_onnxruntime(
    exported: Any, tiny_root: Path, tiny_datamodule: Any
) -> None:
    from bevmtl.checkpoint import load_model
    from bevmtl.export import OrtBackend

    path = exported.files["fp32"]
    assert sorted(p.name for p in path.parent.iterdir() if "model_fp32" in p.name) == [
        "model_fp32.onnx"
    ]  # one self-contained file, no external-data sidecar
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert model.ir_version == 8
    assert [(o.domain, o.version) for o in model.opset_import] == [("", 17)]
    shapes = {
        v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
        for v in (*model.graph.input, *model.graph.output)
    }
    assert shapes == {
        "bev_t0": [1, 3, 64, 64],
        "bev_t1": [1, 3, 64, 64],
        "bev_t2": [1, 3, 64, 64],
        "motion_logits": [1, 2, 64, 64],
    }
    torch_model, _ = load_model(exported.manifest["checkpoint"])
    ort = OrtBackend(path)
    worst = 0.0
    for sample in _val_windows(tiny_datamodule(tiny_root)):
        with torch.no_grad():
            ref = torch_model({"bev": sample["bev"][None]})["motion"]["logits"].numpy()
        got = ort.run(sample["bev"])["motion_logits"]
        worst = max(worst, float(np.abs(got - ref).max()))
        assert (got.argmax(1) == ref.argmax(1)).all()
    assert worst <= 1e-4
    report = exported.manifest["reports"]["parity"]["onnxruntime_fp32"]
    assert report["max_abs_diff"] <= 1e-4 and report["agreement_motion"] == 1.0
    assert report["worst_output"] == "motion_logits" and report["windows"] == 3


def test_int8_qdq_is_symmetric_and_close_to_fp32(exported: Any) -> None:
    rows = {r.name: r for r in exported.rows}
    fp32 = rows["FP32 onnxruntime (CPU)"].metrics
    assert 0.2 < fp32["motion/bev_iou"] < 0.999, "the tiny model must not be degenerate"
    for name in ("INT8 (TensorRT QDQ) onnxruntime (CPU)", "INT8-CPU onnxruntime (CPU)"):
        m = rows[name].metrics
        assert abs(m["motion/bev_iou"] - fp32["motion/bev_iou"]) <= 0.02, name
        assert m["motion/agreement"] >= 0.97, name
        assert rows[name].size_mb < rows["FP32 onnxruntime (CPU)"].size_mb

    model = onnx.load(str(exported.files["int8"]))
    init = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    quant = [n for n in model.graph.node if n.op_type == "QuantizeLinear"]
    assert quant
    for n in quant:  # activations: int8, zero point 0 (TensorRT's explicit quantization)
        zp = init[n.input[2]]
        assert zp.dtype == np.int8 and not zp.any()
    weights = [
        n for n in model.graph.node if n.op_type == "DequantizeLinear" and n.input[0] in init
    ]
    assert any(init[n.input[1]].size > 1 for n in weights)  # per-channel weight scales
    assert all(init[n.input[0]].dtype == np.int8 for n in weights)
    # the TensorRT file: percentile ranges, quantizers only at convolutions, pooling and
    # concatenations (nothing after a Div or Add, the residual normalisation); the CPU file:
    # min-max ranges and onnxruntime's full set
    reports = {k: exported.manifest["variants"][k]["quantization"] for k in ("int8", "int8_cpu")}
    assert reports["int8"]["method"] == "percentile" and reports["int8_cpu"]["method"] == "minmax"
    assert reports["int8"]["op_types"] == ["Conv", "ConvTranspose", "MaxPool", "Concat"]
    assert reports["int8_cpu"]["op_types"] == "onnxruntime default"
    producers = {o: n for n in model.graph.node for o in n.output}
    assert not [
        n.name
        for n in quant
        if producers.get(n.input[0]) is not None and producers[n.input[0]].op_type in ("Div", "Add")
    ]
    kept = reports["int8"]["kept_float"]
    convs = {n.name: n for n in model.graph.node if n.op_type == "Conv"}
    assert kept and set(kept) <= set(convs)
    for name in kept:  # kept-float convolutions read float weights
        assert convs[name].input[1] not in producers or (
            producers[convs[name].input[1]].op_type != "DequantizeLinear"
        )


def test_manifest_records_what_deployment_needs(exported: Any, tiny_ckpt: Path) -> None:
    out = exported.out_dir
    m = read_manifest(out)
    assert m == {**exported.manifest, "_path": str(out / "manifest.json")}
    assert m["grid"]["x_range"] == [0.0, 12.8] and m["grid"]["shape"] == [64, 64]
    assert m["grid"]["resolution"] == 0.2
    assert [c["name"] for c in m["channels"]] == ["max_height", "max_intensity", "log_density"]
    assert m["channels"][0]["z_min"] == -2.73 and m["channels"][2]["density_norm"] == 64.0
    assert m["num_frames"] == 3 and m["frame_order"] == ["t", "t-1", "t-2"]
    assert [(i["name"], i["shape"]) for i in m["inputs"]] == [
        (f"bev_t{k}", [1, 3, 64, 64]) for k in range(3)
    ]
    (output,) = m["outputs"]
    assert output["name"] == "motion_logits" and output["shape"] == [1, 2, 64, 64]
    assert (output["task"], output["key"]) == ("motion", "logits")
    motion = m["tasks"]["motion"]  # the task's export_info, and its outputs
    assert motion["outputs"] == {"logits": "motion_logits"}
    assert motion["classes"] == ["static", "moving"]
    assert motion["point_labels"] == {"static": 9, "moving": 251}
    assert "argmax" in motion["decode"]
    assert motion["decode_options"] == {  # conf/task/motion.yaml's, as the checkpoint ran
        "threshold": 0.5,
        "seed_threshold": 0.9,
        "static_without_past": True,
        "ground_clearance": 0.05,
        "ground_window": 15,
    }
    assert "seed_threshold" in motion["decode"] and "ground_clearance" in motion["decode"]
    assert m["test_time_augmentation"] == "none"  # tta=mirror puts both views into the graph
    assert (m["opset"], m["ir_version"], m["exporter"]) == (17, 8, "torchscript")
    assert m["libraries"]["onnx"] == onnx.__version__ and m["libraries"]["torch"]
    assert m["checkpoint_sha256"] == sha256_file(tiny_ckpt)
    assert m["target"]["name"] == "jetson_orin"
    assert set(m["variants"]) == {"fp32", "fp16", "int8", "int8_cpu"}
    for v in m["variants"].values():
        assert v["sha256"] == sha256_file(out / v["file"])
    rows = json.loads((out / "evaluation.json").read_text())
    assert [r["name"] for r in rows] == [r["name"] for r in m["reports"]["evaluation"]]
    assert (out / "evaluation.md").read_text().count("\n|") >= 5


def test_fp16_onnx_is_float16_inside_with_float32_io(exported: Any) -> None:
    model = onnx.load(str(exported.files["fp16"]))
    onnx.checker.check_model(model, full_check=True)
    types = {numpy_helper.to_array(t).dtype.name for t in model.graph.initializer}
    assert "float16" in types and "float32" not in types
    elem = {v.type.tensor_type.elem_type for v in (*model.graph.input, *model.graph.output)}
    assert elem == {onnx.TensorProto.FLOAT}
    parity = exported.manifest["reports"]["parity"]["onnxruntime_fp16"]
    assert parity["agreement_motion"] >= 0.99 and parity["max_abs_diff"] < 0.1


def _fake_trtexec(tmp_path: Path) -> tuple[Path, Path]:
    log = tmp_path / "calls.txt"
    tool = tmp_path / "trtexec"
    tool.write_text(f'#!/usr/bin/env bash\necho "$*" >> {log}\n')
    tool.chmod(tool.stat().st_mode | stat.S_IEXEC)
    return tool, log


def _run_script(script: Path, tool: Path, version: str, **env: str) -> list[str]:
    log = tool.parent / "calls.txt"
    log.unlink(missing_ok=True)
    environ = {**os.environ, "TRTEXEC": str(tool), "TRT_VERSION": version, **env}
    subprocess.run(["bash", str(script)], check=True, capture_output=True, env=environ)
    return log.read_text().splitlines()


@pytest.mark.parametrize("name", ["jetson_xavier", "jetson_orin", "cpu"])
def test_build_engine_script_per_target(name: str, tmp_path: Path, compose_cfg: Any) -> None:
    from bevmtl.config import build
    from bevmtl.export.target import build_script

    target = build(compose_cfg("export", ["ckpt_path=x", f"export={name}"], tmp_path).export)
    files = {"fp32": "model_fp32.onnx", "fp16": "model_fp16.onnx", "int8": "model_int8.onnx"}
    if name == "cpu":
        assert not target.engine
        with pytest.raises(ValueError, match="runs no TensorRT engine"):
            build_script(target, files)
        return
    script = tmp_path / "build_engine.sh"
    script.write_text(build_script(target, files))
    tool, _ = _fake_trtexec(tmp_path)
    ws = "--memPoolSize=workspace:1024"
    weak = [
        f"--onnx=model_fp32.onnx --saveEngine=model_fp32.plan {ws}",
        f"--onnx=model_fp32.onnx --saveEngine=model_fp16.plan {ws} --fp16",
        f"--onnx=model_int8.onnx --saveEngine=model_int8.plan {ws} --int8 --fp16",
    ]
    if name == "jetson_xavier":
        assert target.jetpack == "5.1" and target.tensorrt == ("8.5",)
        dla = f"--onnx=model_fp32.onnx --saveEngine=model_fp16_dla0.plan {ws} --fp16"
        assert _run_script(script, tool, "8.5.2") == [
            *weak,
            f"{dla} --useDLACore=0 --allowGPUFallback",
        ]
    else:
        assert target.tensorrt == ("8.6", "10.3") and target.dla_core is None
        assert _run_script(script, tool, "8.6.2") == weak
        assert _run_script(script, tool, "10.3.0") == weak
        assert _run_script(script, tool, "10.3.0", STRONGLY_TYPED="1") == [
            f"--onnx=model_fp32.onnx --saveEngine=model_fp32.plan {ws}",
            f"--onnx=model_fp16.onnx --saveEngine=model_fp16.plan {ws} --stronglyTyped",
            f"--onnx=model_int8.onnx --saveEngine=model_int8.plan {ws} --stronglyTyped",
        ]
    # TensorRT 11 has no precision flags: each engine from the ONNX of its precision
    assert _run_script(script, tool, "11.4.1") == [
        f"--onnx=model_{p}.onnx --saveEngine=model_{p}.plan {ws}" for p in ("fp32", "fp16", "int8")
    ]
    bad = subprocess.run(
        ["bash", str(script)],
        capture_output=True,
        text=True,
        env={**os.environ, "TRTEXEC": str(tool), "TRT_VERSION": "unknown"},
    )
    assert bad.returncode == 2 and "TRT_VERSION" in bad.stderr


def test_export_folder_has_build_script(exported: Any) -> None:
    script = exported.files["build_engine.sh"]
    assert os.access(script, os.X_OK)
    text = script.read_text()
    assert exported.manifest["checkpoint_sha256"] in text
    assert "bev_t0 (1, 3, 64, 64)" in text
    subprocess.run(["bash", "-n", str(script)], check=True)


def test_bad_checkpoints_are_named(tiny_root: Path, tmp_path: Path, tiny_datamodule: Any) -> None:
    from bevmtl.checkpoint import CheckpointError
    from bevmtl.export import export_checkpoint

    dm = tiny_datamodule(tiny_root)
    other = tmp_path / "other.ckpt"
    torch.save(
        {
            "state_dict": {"model.x": torch.zeros(1)},
            "hyper_parameters": {"config": {"model": {"_target_": "torch.nn.Identity"}}},
        },
        other,
    )
    with pytest.raises(CheckpointError, match=r"'torch\.nn\.Identity' is not an allowed target"):
        export_checkpoint(other, dm, tmp_path / "out")
    with pytest.raises(CheckpointError, match="do not fit"):
        export_checkpoint(other, dm, tmp_path / "out", trusted_targets=["torch.nn.Identity"])
    empty = tmp_path / "identity.ckpt"
    torch.save(
        {
            "state_dict": {},
            "hyper_parameters": {"config": {"model": {"_target_": "torch.nn.Identity"}}},
        },
        empty,
    )
    with pytest.raises(CheckpointError, match="not a bevmtl MultiTaskModel"):
        export_checkpoint(empty, dm, tmp_path / "out", trusted_targets=["torch.nn.Identity"])
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "weights": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match="no bevmtl model config"):
        export_checkpoint(foreign, dm, tmp_path / "out")


def test_wrong_grid_checkpoint_and_wrong_window_shape(
    exported: Any, tiny_root: Path, tmp_path: Path, export_cfg: Any
) -> None:
    from bevmtl.checkpoint import (
        CheckpointError,
        apply_trained_data,
        check_data,
        read_checkpoint,
        stored_config,
    )
    from bevmtl.config import build
    from bevmtl.export import InputShapeError, OrtBackend, open_backend
    from bevmtl.export.graph import GraphIO, TensorSpec

    ckpt = Path(exported.manifest["checkpoint"])
    cfg = export_cfg(tiny_root, ckpt, tmp_path, "data.num_frames=2", "data.grid.resolution=0.1")
    stored = stored_config(read_checkpoint(ckpt), ckpt)
    with pytest.raises(CheckpointError, match="num_frames"):  # a data module built by hand
        check_data(stored, build(cfg.data), "ckpt_path=x")
    apply_trained_data(cfg.data, stored, "ckpt_path=x")  # what bevmtl-export does first
    assert cfg.data.num_frames == 3 and cfg.data.grid.resolution == 0.2
    check_data(stored, build(cfg.data), "ckpt_path=x")
    ort = open_backend(exported.out_dir, "onnxruntime", "int8")
    with pytest.raises(InputShapeError, match=r"bev_t0 \(1, 3, 64, 64\)"):
        ort.run(np.zeros((3, 3, 32, 32), np.float32))
    with pytest.raises(InputShapeError, match="'bev_t1' expects shape"):
        ort.run_feeds({f"bev_t{k}": np.zeros((1, 3, 64, 64 if k != 1 else 32)) for k in range(3)})
    other = GraphIO(tuple(TensorSpec(f"bev_t{k}", (1, 3, 128, 96)) for k in range(3)), ())
    with pytest.raises(InputShapeError, match="another grid"):
        OrtBackend(exported.files["fp32"], other)
    from bevmtl.export import ManifestError

    with pytest.raises(ManifestError, match="no 'fp64' variant"):
        open_backend(exported.out_dir, "onnxruntime", "fp64")
    with pytest.raises(ManifestError, match="no manifest"):
        open_backend(tmp_path, "onnxruntime", "fp32")


def test_missing_calibration_set(
    exported: Any, tiny_root: Path, tmp_path: Path, export_cfg: Any
) -> None:
    from bevmtl.cli.export import run_export
    from bevmtl.export import CalibrationError
    from bevmtl.export.onnx import read_io
    from bevmtl.export.quantize import quantize_int8

    fp32 = exported.files["fp32"]
    with pytest.raises(CalibrationError, match="no calibration windows"):
        quantize_int8(fp32, tmp_path / "q.onnx", [], read_io(fp32), source="split 'train'")
    with pytest.raises(CalibrationError, match=r"calibration window 0 has shape \(3, 3, 32, 32\)"):
        quantize_int8(fp32, tmp_path / "q.onnx", [np.zeros((3, 3, 32, 32))], read_io(fp32))
    ckpt = Path(exported.manifest["checkpoint"])
    cfg = export_cfg(tiny_root, ckpt, tmp_path, "export=cpu", "options.calibration_windows=0")
    with pytest.raises(CalibrationError, match="calibration_windows=0"):
        run_export(cfg)
    cfg = export_cfg(tiny_root, ckpt, tmp_path, "export=cpu", "options.calibration_split=nosuch")
    with pytest.raises(CalibrationError, match=r"'nosuch' is not one of data\.splits"):
        run_export(cfg)
    assert not list(tmp_path.glob("*.onnx"))  # checked before anything is written


def test_export_rejects_ir_older_than_opset(exported: Any, tmp_path: Path) -> None:
    from bevmtl.checkpoint import load_model
    from bevmtl.export import DeployableGraph, ExportError
    from bevmtl.export.onnx import export_onnx

    model, _ = load_model(exported.manifest["checkpoint"])
    graph = DeployableGraph(model, (3, 3, 64, 64))
    with pytest.raises(ExportError, match="ir_version=7 cannot hold opset 17"):
        export_onnx(graph, tmp_path / "m.onnx", opset=17, ir_version=7)
    with pytest.raises(ExportError, match="exporter='jit'"):
        export_onnx(graph, tmp_path / "m.onnx", exporter="jit")
    io = export_onnx(graph, tmp_path / "m13.onnx", opset=13, ir_version=7)
    assert onnx.load(str(tmp_path / "m13.onnx")).ir_version == 7 and io.input_names[0] == "bev_t0"


def test_dynamo_exporter_gives_the_same_graph(exported: Any, tmp_path: Path) -> None:
    pytest.importorskip("onnxscript", reason="exporter='dynamo' needs the onnxscript package")
    from bevmtl.checkpoint import load_model
    from bevmtl.export import DeployableGraph, OrtBackend
    from bevmtl.export.onnx import export_onnx

    model, _ = load_model(exported.manifest["checkpoint"])
    graph = DeployableGraph(model, (3, 3, 64, 64))
    export_onnx(graph, tmp_path / "d.onnx", exporter="dynamo")
    assert onnx.load(str(tmp_path / "d.onnx")).ir_version == 8
    x = np.random.default_rng(0).random((3, 3, 64, 64), dtype=np.float32)
    a = OrtBackend(tmp_path / "d.onnx").run(x)["motion_logits"]
    b = OrtBackend(exported.files["fp32"]).run(x)["motion_logits"]
    assert np.abs(a - b).max() <= 1e-4


def test_tensorrt_engine_parity(exported: Any, tmp_path: Path) -> None:
    pytest.importorskip(
        "tensorrt", reason="TensorRT Python package not installed: engine build and parity skipped"
    )
    if not torch.cuda.is_available():
        pytest.skip("TensorRT is installed but no CUDA GPU is visible: engine build skipped")
    from bevmtl.export import OrtBackend
    from bevmtl.export.tensorrt import TensorRTBackend, build_engine

    fp32 = exported.files["fp32"]
    plan = build_engine(fp32, tmp_path / "model_fp32.plan", "fp32")
    trt = TensorRTBackend(plan, fp32)
    x = np.random.default_rng(0).random((3, 3, 64, 64), dtype=np.float32)
    ref = OrtBackend(fp32).run(x)["motion_logits"]
    assert np.abs(trt.run(x)["motion_logits"] - ref).max() <= 1e-3
    half = TensorRTBackend(build_engine(fp32, tmp_path / "model_fp16.plan", "fp16"), fp32)
    assert (half.run(x)["motion_logits"].argmax(1) == ref.argmax(1)).mean() >= 0.99


@pytest.mark.slow
def test_callback_exports_after_fast_dev_run(
    tiny_root: Path, tmp_path: Path, train_cfg: Any
) -> None:
    from bevmtl.cli.train import train

    cfg = train_cfg(
        tiny_root,
        tmp_path,
        "trainer.fast_dev_run=true",
        "callbacks=export",
        "export@callbacks.export.target=cpu",
        "callbacks.export.options.calibration_windows=2",
        "callbacks.export.options.parity_windows=2",
        "callbacks.export.options.eval_windows=2",
        "callbacks.export.options.latency_repeat=1",
    )
    train(cfg)
    out = tmp_path / "export"
    m = read_manifest(out)
    # fast_dev_run saves no checkpoint: the callback wrote the weights it exported
    assert m["checkpoint_sha256"] == sha256_file(out / "source.ckpt")
    assert m["target"]["name"] == "cpu" and set(m["variants"]) == {"fp32", "int8", "int8_cpu"}
    for v in m["variants"].values():
        assert (out / v["file"]).is_file()
    assert (out / "evaluation.md").is_file() and not (out / "build_engine.sh").exists()
    assert m["reports"]["parity"]["onnxruntime_fp32"]["max_abs_diff"] <= 1e-4


# ----------------------------------------------------------------------------- atomic export


def _snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``: relative path -> bytes."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def _temporaries(root: Path) -> list[Path]:
    """Staging folders or files a write left under ``root`` (``.<name>.*.tmp``, ``.old-*``)."""
    return sorted(p for p in root.rglob(".*") if ".tmp" in p.name or ".old-" in p.name)


def _copy_export(exported: Any, folder: Path) -> Path:
    import shutil

    shutil.copytree(exported.out_dir, folder)
    return folder


#: A parity gate no export passes (a max abs difference is never below 0), fast settings.
IMPOSSIBLE_PARITY = ("export=cpu", "options.evaluate=false", "options.parity_atol=-1.0")


def test_failed_parity_gate_writes_nothing(
    exported: Any, tiny_root: Path, tiny_ckpt: Path, tmp_path: Path, export_cfg: Any
) -> None:
    from bevmtl.cli.export import run_export
    from bevmtl.export import ExportError, open_backend

    fresh = tmp_path / "runs" / "fresh"
    cfg = export_cfg(tiny_root, tiny_ckpt, tmp_path / "run", *IMPOSSIBLE_PARITY, f"out_dir={fresh}")
    with pytest.raises(ExportError, match=r"parity_atol=-1\.0; the export was not written") as err:
        run_export(cfg)
    assert "\n" not in str(err.value) and f"out_dir={fresh}" in str(err.value)
    assert not fresh.exists() and not list(fresh.parent.iterdir())  # no manifest, no staging

    # over a previous complete export (and a file of the user's): all of it byte-identical
    previous = _copy_export(exported, tmp_path / "previous")
    (previous / "notes.txt").write_text("not part of the export\n")
    before = _snapshot(previous)
    cfg = export_cfg(
        tiny_root, tiny_ckpt, tmp_path / "run", *IMPOSSIBLE_PARITY, f"out_dir={previous}"
    )
    with pytest.raises(ExportError, match="parity_atol"):
        run_export(cfg)
    assert _snapshot(previous) == before
    assert not _temporaries(tmp_path), _temporaries(tmp_path)
    assert open_backend(previous, "onnxruntime", "int8").precision == "int8"  # still deployable

    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("x\n")
    cfg = export_cfg(
        tiny_root, tiny_ckpt, tmp_path / "run", "export=cpu", f"out_dir={not_a_folder}"
    )
    with pytest.raises(ExportError, match="exists and is not a folder"):
        run_export(cfg)
    assert not_a_folder.read_text() == "x\n"


def test_export_over_a_previous_one_replaces_its_files_only(
    exported: Any, tiny_root: Path, tiny_ckpt: Path, tmp_path: Path, export_cfg: Any
) -> None:
    from bevmtl.cli.export import run_export
    from bevmtl.export import open_backend

    previous = _copy_export(exported, tmp_path / "previous")  # the Orin export: fp16, script, ...
    (previous / ".hydra").mkdir()  # the Hydra run folder bevmtl-export writes into by default
    (previous / ".hydra" / "config.yaml").write_text("task_name: export\n")
    (previous / "notes.txt").write_text("kept\n")
    cfg = export_cfg(
        tiny_root,
        tiny_ckpt,
        tmp_path,
        "export=cpu",
        "options.evaluate=false",
        f"out_dir={previous}",
    )
    result = run_export(cfg)
    assert sorted(p.name for p in previous.iterdir()) == [
        ".hydra",
        "manifest.json",
        "model_fp32.onnx",
        "model_int8.onnx",
        "model_int8_cpu.onnx",
        "notes.txt",
    ]  # the Orin export's fp16 file, build script and evaluation went with it
    assert (previous / ".hydra" / "config.yaml").read_text() == "task_name: export\n"
    m = read_manifest(previous)
    assert m["complete"] is True and m["target"]["name"] == "cpu"
    for v in m["variants"].values():
        assert v["sha256"] == sha256_file(previous / v["file"])
    assert result.out_dir == previous
    assert all(p.parent == previous and p.is_file() for p in result.files.values())
    assert not _temporaries(tmp_path), _temporaries(tmp_path)
    assert open_backend(previous, "onnxruntime", "int8_cpu").precision == "int8_cpu"


def test_open_backend_refuses_missing_or_changed_variant_files(
    exported: Any, tmp_path: Path
) -> None:
    from bevmtl.export import ManifestError, open_backend
    from bevmtl.infer import StreamingSegmenter

    folder = _copy_export(exported, tmp_path / "export")
    fp32 = folder / "model_fp32.onnx"
    original = fp32.read_bytes()

    def refused(pattern: str, precision: str = "fp32") -> None:
        for opener in (
            lambda: open_backend(folder, "onnxruntime", precision),
            lambda: StreamingSegmenter.from_export(folder, precision=precision),
        ):
            with pytest.raises(ManifestError, match=pattern) as err:
                opener()
            assert "\n" not in str(err.value)

    fp32.write_bytes(original[: len(original) // 2])  # truncated
    refused(rf"model_fp32\.onnx: {len(original) // 2} bytes, .*manifest\.json records")
    changed = bytearray(original)
    changed[-1] ^= 1  # same size, another byte
    fp32.write_bytes(bytes(changed))
    refused(r"model_fp32\.onnx: sha256 differs from the one .*manifest\.json records")
    fp32.write_bytes(original)
    assert open_backend(folder, "onnxruntime", "fp32").precision == "fp32"
    (folder / "model_int8.onnx").unlink()
    refused(r"model_int8\.onnx: listed by .*manifest\.json \(int8 variant\) but not there", "int8")
    assert open_backend(folder, "onnxruntime", "int8_cpu").precision == "int8_cpu"

    path = folder / "manifest.json"
    manifest = json.loads(path.read_text())
    path.write_text(json.dumps({**manifest, "complete": False}))
    refused("marked complete=False: not a finished export")
    # written before the mark existed: it reads unless its own reports record a failed gate
    old = json.loads(json.dumps({k: v for k, v in manifest.items() if k != "complete"}))
    path.write_text(json.dumps(old))
    assert read_manifest(folder)["num_frames"] == 3
    old["reports"]["parity"]["onnxruntime_fp32"]["max_abs_diff"] = 0.5
    path.write_text(json.dumps(old))
    refused(r"records a failed parity check \(FP32 max abs logit difference 0\.5 above")
    outside = json.loads(json.dumps(manifest))
    outside["variants"]["fp32"]["file"] = "../model_fp32.onnx"
    path.write_text(json.dumps(outside))
    refused("is not the name of a file in the export folder")


def test_evaluation_figures_are_the_task_metrics(
    exported: Any, tiny_root: Path, tiny_datamodule: Any
) -> None:
    """The table's motion figures are what the motion task's metrics give for the PyTorch
    model's decoded masks (the checkpoint's decode options: threshold and seeds) on every
    validation window (the evaluation goes through the Task contract; the points with its
    ground rule, from their heights, and the cells trimmed to those holding a moving point)."""
    from bevmtl.checkpoint import load_model
    from bevmtl.tasks.motion import MovingIoU, PointMovingIoU, cells_of_points, points_from_cells

    model, _ = load_model(exported.manifest["checkpoint"])
    task = model.tasks["motion"]
    assert task.seed_threshold == 0.9  # conf/task/motion.yaml's hysteresis is in the table
    assert (task.ground_clearance, task.ground_window) == (0.05, 15)  # and its ground rule
    iou, skip, point = MovingIoU(), MovingIoU(skip_empty_frames=True), PointMovingIoU()
    for sample in _val_windows(tiny_datamodule(tiny_root)):
        with torch.no_grad():
            raw = model({"bev": sample["bev"][None]})["motion"]
        decoded = task.decode(raw)["moving"]
        cells, z = sample["point_cells"], sample["point_z"]
        points = points_from_cells(decoded[0], cells, z, 0.05, 15)
        moving = cells_of_points(points, cells, decoded.shape[1:])[None]
        iou.update(moving, sample["motion"][None])
        skip.update(moving, sample["motion"][None])
        point.update(decoded, [cells], [sample["point_motion"]], [z], 0.05, 15)
    row = {r.name: r for r in exported.rows}["FP32 PyTorch (CPU)"]
    assert row.windows == 6 and row.metrics["windows"] == 6
    assert row.metrics["motion/bev_iou"] == pytest.approx(float(iou.compute()), abs=1e-6)
    assert row.metrics["motion/bev_iou_skip_empty"] == pytest.approx(float(skip.compute()))
    assert row.metrics["motion/point_iou"] == pytest.approx(float(point.compute()), abs=1e-6)
    assert row.metrics["motion/agreement"] == 1.0 and row.metrics["motion/max_abs_diff"] == 0.0
    header = exported.table.splitlines()[2]
    for column in ("motion/bev_iou", "Δ motion/bev_iou (points)", "motion/agreement"):
        assert f"| {column} |" in header
    # the FP16 and INT8 files keep the record of each output's task and key
    from bevmtl.export.onnx import read_io

    for precision in ("fp16", "int8", "int8_cpu"):
        (spec,) = read_io(exported.files[precision]).outputs
        assert (spec.name, spec.task, spec.key) == ("motion_logits", "motion", "logits")


# ----------------------------------------------------------------------------- multi-task export


@pytest.fixture(scope="module")
def multitask(tiny_root: Path, compose_cfg: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """``(model, data)``: an untrained tiny multi-task model (the shared backbone with the
    detection and motion heads) and its data module, from ``experiment=multitask``."""
    from bevmtl.config import build

    cfg = compose_cfg(
        "train",
        [
            "experiment=multitask",
            f"data.root={tiny_root}",
            *TINY_TRAIN,
            "data.cache=false",
            "backbone.widths=[8,8,16,16,16]",
            "tasks.detection.head.hidden_channels=8",
        ],
        tmp_path_factory.mktemp("multitask"),
    )
    torch.manual_seed(0)
    return build(cfg.model).eval(), build(cfg.data)


def test_multitask_export_scores_every_task(multitask: Any, tmp_path: Path) -> None:
    from bevmtl.export import ExportOptions, ExportTarget, export_model

    model, data = multitask
    options = ExportOptions(parity_windows=2, eval_windows=3, latency_repeat=1, threads=1)
    result = export_model(
        model, data, tmp_path / "export", ExportTarget(precisions=("fp32",)), options
    )
    rows = {r.name: r.metrics for r in result.rows}
    assert list(rows) == ["FP32 PyTorch (CPU)", "FP32 onnxruntime (CPU)"]
    ref, ort = rows["FP32 PyTorch (CPU)"], rows["FP32 onnxruntime (CPU)"]
    for key in ("motion/bev_iou", "motion/point_iou", "detection/map_2.0m", "detection/map_iou0.7"):
        assert 0.0 <= ref[key] <= 1.0 and 0.0 <= ort[key] <= 1.0, key
    assert ort["motion/bev_iou"] == pytest.approx(ref["motion/bev_iou"], abs=1e-3)
    assert ref["motion/agreement"] == ref["detection/agreement"] == 1.0
    assert ort["motion/agreement"] >= 0.99 and 0.0 <= ort["detection/agreement"] <= 1.0
    assert ort["detection/max_abs_diff"] <= 1e-4 and ref["windows"] == 3
    header = result.table.splitlines()[2]
    for column in ("motion/bev_iou", "detection/map_2.0m", "detection/agreement"):
        assert f"| {column} |" in header
    assert header.index("| detection/") < header.index("| motion/")  # the model's task order
    m = result.manifest
    assert list(m["tasks"]) == ["detection", "motion"]
    assert m["tasks"]["detection"]["classes"] == ["car", "pedestrian", "cyclist"]
    assert m["tasks"]["detection"]["outputs"]["heatmap"] == "detection_heatmap"
    assert m["tasks"]["motion"]["outputs"] == {"logits": "motion_logits"}
    assert {(o["task"], o["key"]) for o in m["outputs"]} >= {
        ("detection", "yaw_res"),
        ("motion", "logits"),
    }
    parity = m["reports"]["parity"]["onnxruntime_fp32"]
    names = [o["name"] for o in m["outputs"]]
    assert sorted(k for k in parity if k.startswith("max_abs_diff_")) == sorted(
        f"max_abs_diff_{n}" for n in names
    )
    assert parity["max_abs_diff"] == max(parity[f"max_abs_diff_{n}"] for n in names) <= 1e-4
    assert {"agreement_detection", "agreement_motion"} <= set(parity)


@pytest.mark.parametrize("corrupt", ["offset", "nan"])
def test_parity_gate_catches_a_corrupted_detection_output(
    multitask: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, corrupt: str
) -> None:
    """Every graph output is gated, not only the motion logits: onnxruntime answering a detection
    output slightly off (or NaN) stops the export."""
    import bevmtl.export.pipeline as pipeline
    from bevmtl.export import ExportError, ExportOptions, ExportTarget, export_model

    class Tampered(pipeline.OrtBackend):
        def run(self, frames: Any) -> dict[str, np.ndarray]:
            out = super().run(frames)
            z = out["detection_z"].copy()
            if corrupt == "nan":
                z[0, 0, 0, 0] = np.nan
            else:
                z += 1e-2
            return {**out, "detection_z": z}

    monkeypatch.setattr(pipeline, "OrtBackend", Tampered)
    model, data = multitask
    options = ExportOptions(parity_windows=2, evaluate=False, threads=1)
    shown = "inf" if corrupt == "nan" else r"0\.01"
    with pytest.raises(
        ExportError, match=rf"by {shown} \(max abs difference, output detection_z\)"
    ):
        export_model(model, data, tmp_path / "out", ExportTarget(precisions=("fp32",)), options)
    assert not (tmp_path / "out").exists()


def test_the_tensorrt_int8_file_keeps_the_residual_normalisation_in_float(
    tmp_path: Path,
) -> None:
    """A residual ``R = F_0 F_1 / (max + eps)`` of a channel in [0, 1] and one in [0, 0.1] (a
    share channel): the small channel's products (< 0.01) lie within about one step of the
    product's one int8 scale, so onnxruntime's full operator set (what the TensorRT file used to
    quantize) loses them, while ``TENSORRT_OP_TYPES`` (convolutions, pooling, concatenations)
    keeps the product and its normalisation in float and only the inputs' rounding is left."""
    import onnxruntime as ort

    from bevmtl.export.onnx import read_io
    from bevmtl.export.quantize import TENSORRT_OP_TYPES, quantize_int8
    from bevmtl.models.residual import ResidualLayer

    class ResidualThenConv(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.residual = ResidualLayer("mul")
            self.conv = torch.nn.Conv2d(2, 2, 1, bias=False)
            with torch.no_grad():
                self.conv.weight.copy_(torch.eye(2)[:, :, None, None])

        def forward(self, t0: torch.Tensor, t1: torch.Tensor) -> torch.Tensor:
            res = self.residual(torch.stack([t0, t1], dim=1))  # (1, 1, 2, H, W), each in [0, 1]
            return self.conv(res[:, 0])

    gen = np.random.default_rng(0)

    def window() -> np.ndarray:
        w = gen.uniform(0.0, 1.0, (2, 2, 16, 16)).astype(np.float32)
        w[:, 1] *= 0.1
        return w

    src = tmp_path / "fp32.onnx"
    names = {"input_names": ["bev_t0", "bev_t1"], "output_names": ["motion_logits"]}
    example = tuple(torch.from_numpy(window()[k][None]) for k in range(2))
    torch.onnx.export(
        ResidualThenConv().eval(), example, str(src), dynamo=False, opset_version=17, **names
    )
    io = read_io(src)
    tests = [window() for _ in range(4)]

    def outputs(path: Path) -> np.ndarray:
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        return np.stack(
            [sess.run(None, {"bev_t0": w[0][None], "bev_t1": w[1][None]})[0] for w in tests]
        )

    want = outputs(src)
    assert want[:, 0, 1].max() == pytest.approx(1.0, abs=0.02)  # the small channel, normalised
    errors = {}
    for label, op_types in (("all", None), ("tensorrt", TENSORRT_OP_TYPES)):
        dst = tmp_path / f"{label}.onnx"
        report = quantize_int8(
            src, dst, [window() for _ in range(8)], io, keep_float=(), op_types=op_types
        )
        assert report.quantized == 1
        errors[label] = float(np.abs(outputs(dst)[:, 0, 1] - want[:, 0, 1]).mean())
    # mean absolute error of the small channel's normalised residual (in [0, 1])
    assert errors["all"] > 0.1
    assert errors["tensorrt"] < 0.03
