"""Bad inputs through the real command-line tools: one line, exit code 2, nothing half-written.

The contract (``bevmtl.cli.common.cli_errors``): every project error of every CLI (data,
checkpoint, grid, manifest, export, config) prints exactly ``bevmtl-<command>: error: <message
naming the file or key>`` as one line on stderr, exits with code 2, shows no traceback
(``BEVMTL_TRACEBACK=1`` shows it instead) and leaves no partial output: no ``.label`` files, no
manifest, no temporary ``.*.tmp`` files, no checkpoint.

The catalogue is a table: each ``case_*`` function builds one bad input under its test's
``tmp_path`` and returns a :class:`Case` (the command, its arguments, what the error line must
name, what must not exist afterwards); :func:`test_cli_error` runs it as one process of its own
(``python -m bevmtl.cli.<command>``, ``cwd=tmp_path``; ``cli_process`` in conftest.py forks it
from a server that has imported torch and Hydra once). Checkpoint cases start from one real
Lightning checkpoint trained once per session (``tiny_lightning_ckpt`` in conftest.py); the
security cases are copies of it whose stored model config names a callable that would write a
file if it were built. :func:`test_python_api_refuses_bad_checkpoints` hands the same files to
the Python API.
"""

from __future__ import annotations

import http.server
import json
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
import torch
from conftest import (
    TINY_CLI_TRAIN,
    CLIProcess,
    cli_data_args,
    cli_env,
    merge_overrides,
    temp_leftovers,
    write_sequence,
)

from bevmtl.data.semantickitti import KITTI_TR_SEQ00, write_calib, write_label

# ----------------------------------------------------------------------------- running


def run_cli(
    cli_process: CLIProcess,
    cmd: str,
    args: list[str],
    cwd: Path,
    env: dict[str, str] | None = None,
    timeout: float = 300,
) -> subprocess.CompletedProcess[str]:
    """``python -m bevmtl.cli.<cmd> <args>`` in ``cwd``, as a process of its own."""
    # a download (torch.hub) lands in cwd, never in the user's ~/.cache/torch
    env = {"TORCH_HOME": str(cwd / "torch_home"), **(env or {})}
    return cli_process(cmd, args, cwd, cli_env(**env), timeout=timeout)


# ----------------------------------------------------------------------------- the table


@dataclass
class Case:
    """One catalogue entry.

    Attributes:
        cmd: the CLI (``eval`` runs ``bevmtl.cli.eval``, its messages start ``bevmtl-eval:``).
        args: its arguments (Hydra overrides or argparse flags).
        names: substrings the error line must contain (the file name or the key).
        forbidden: globs under ``tmp_path`` that must match nothing afterwards.
        expect: ``error`` (exit 2, one line), ``ok`` (exit 0), ``either`` (``check`` decides).
        check: further checks on the finished process (marker files, summaries, ...).
        cleanup: called after the process ended (stops a server).
        env: extra environment variables.
    """

    cmd: str
    args: list[str]
    names: tuple[str, ...] = ()
    forbidden: tuple[str, ...] = ()
    expect: Literal["error", "ok", "either"] = "error"
    check: Callable[[subprocess.CompletedProcess[str]], None] | None = None
    cleanup: Callable[[], None] | None = None
    env: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class Ctx:
    """What a case builder gets: its own folder and the session's real checkpoint."""

    tmp: Path
    ckpt: Path


CASES: dict[str, Callable[[Ctx], Case]] = {}


def case(fn: Callable[[Ctx], Case]) -> Callable[[Ctx], Case]:
    CASES[fn.__name__.removeprefix("case_")] = fn
    return fn


#: What each command writes on success, i.e. must not have written after an error.
EVAL_OUT = ("out/predictions/**/*.label", "out/metrics.json", "out/metrics.md")
EXPORT_OUT = ("out/manifest.json", "out/*.onnx", "out/evaluation.*", "out/build_engine.sh")
VIZ_OUT = ("out/*.png", "out/*.gif")
TRAIN_OUT = ("out/checkpoints/*.ckpt", "out/metrics.json")
INFER_OUT = ("pred/**/*.label",)


def data_root(tmp: Path, scans_01: int = 5) -> Path:
    """``tmp/data``: sequences 00 (train, 5 scans) and 01 (val, ``scans_01`` scans), 100 points
    per scan, labelled; the files each case then breaks."""
    root = tmp / "data"
    write_sequence(root, "00", num_scans=5, seed=0)
    write_sequence(root, "01", num_scans=scans_01, seed=1)
    return root


def seq01(root: Path) -> Path:
    return root / "sequences" / "01"


def viz_args(root: Path, *extra: str) -> list[str]:
    return merge_overrides(
        [*cli_data_args(root), "split=val", "windows=[2]", "hydra.run.dir=out"], *extra
    )


def eval_args(root: Path, ckpt: Path | str, *extra: str) -> list[str]:
    return merge_overrides([*cli_data_args(root), f"ckpt_path={ckpt}", "hydra.run.dir=out"], *extra)


def export_args(root: Path, ckpt: Path | str, *extra: str) -> list[str]:
    fast = [
        "export=cpu",
        "options.evaluate=false",
        "options.calibration_windows=2",
        "options.parity_windows=2",
        "options.latency_repeat=1",
        "options.threads=1",
    ]
    return merge_overrides(
        [*cli_data_args(root), f"ckpt_path={ckpt}", *fast, "hydra.run.dir=out"], *extra
    )


def train_args(root: Path, *extra: str) -> list[str]:
    base = [*cli_data_args(root), *TINY_CLI_TRAIN[6:], "hydra.run.dir=out"]
    return merge_overrides(base, *extra)


def infer_args(root: Path, ckpt: Path | str, *extra: str) -> list[str]:
    return ["--ckpt", str(ckpt), "--sequence", str(seq01(root)), "--out", "pred", *extra]


# ----------------------------------------------------------------------------- data files


def _truncate(path: Path, drop: int) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - drop])


def _edit_pose(seq: Path, line: int, edit: Callable[[np.ndarray], np.ndarray]) -> None:
    """Replace line ``line`` (0-based) of ``poses.txt`` by ``edit`` of its 3x4 matrix."""
    path = seq / "poses.txt"
    lines = path.read_text().splitlines()
    m = np.array(lines[line].split(), dtype=np.float64).reshape(3, 4)
    lines[line] = " ".join(f"{v:.12e}" for v in edit(m).ravel())
    path.write_text("\n".join(lines) + "\n")


def _scaled(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[:3, :3] *= 1.1  # det 1.331: a scaling, not a rotation
    return out


#: A shear with determinant 1: passes a det check, still not a rotation (R^T R != I).
SHEAR = np.array([[1.0, 0.3, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def _sheared(m: np.ndarray) -> np.ndarray:
    out = m.copy()
    out[:3, :3] = out[:3, :3] @ SHEAR
    return out


def _write_tr(seq: Path, edit: Callable[[np.ndarray], np.ndarray]) -> None:
    tr = edit(KITTI_TR_SEQ00.copy()[:3])
    write_calib(seq / "calib.txt", {"P0": np.eye(4)[:3], "Tr": tr})


@case
def case_data_bin_not_multiple_of_16(c: Ctx) -> Case:
    root = data_root(c.tmp)
    _truncate(seq01(root) / "velodyne" / "000002.bin", 3)
    return Case("viz", viz_args(root), ("000002.bin",), VIZ_OUT)


@case
def case_data_bin_empty(c: Ctx) -> Case:
    root = data_root(c.tmp)
    (seq01(root) / "velodyne" / "000002.bin").write_bytes(b"")
    return Case("eval", eval_args(root, c.ckpt), ("000002.bin",), EVAL_OUT)


@case
def case_data_label_count_mismatch(c: Ctx) -> Case:
    root = data_root(c.tmp)
    write_label(seq01(root) / "labels" / "000001.label", np.full(99, 9, dtype=np.uint16))
    return Case("viz", viz_args(root), ("000001.label",), VIZ_OUT)


@case
def case_data_poses_11_numbers(c: Ctx) -> Case:
    root = data_root(c.tmp)
    path = seq01(root) / "poses.txt"
    lines = path.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:11])
    path.write_text("\n".join(lines) + "\n")
    return Case("viz", viz_args(root), ("poses.txt",), VIZ_OUT)


@case
def case_data_poses_text(c: Ctx) -> Case:
    root = data_root(c.tmp)
    path = seq01(root) / "poses.txt"
    lines = path.read_text().splitlines()
    lines[2] = "abc " + " ".join(lines[2].split()[1:])
    path.write_text("\n".join(lines) + "\n")
    return Case("eval", eval_args(root, c.ckpt), ("poses.txt",), EVAL_OUT)


@case
def case_data_poses_too_few_lines(c: Ctx) -> Case:
    root = data_root(c.tmp)
    path = seq01(root) / "poses.txt"
    path.write_text("\n".join(path.read_text().splitlines()[:2]) + "\n")
    return Case("infer", infer_args(root, c.ckpt), ("poses.txt",), INFER_OUT)


@case
def case_data_pose_scaled_rotation(c: Ctx) -> Case:
    root = data_root(c.tmp)
    _edit_pose(seq01(root), 1, _scaled)
    return Case("viz", viz_args(root), ("poses.txt",), VIZ_OUT)


@case
def case_data_pose_shear_det_one(c: Ctx) -> Case:
    root = data_root(c.tmp)
    _edit_pose(seq01(root), 2, _sheared)
    return Case("eval", eval_args(root, c.ckpt), ("poses.txt",), EVAL_OUT)


@case
def case_data_calib_tr_scaled(c: Ctx) -> Case:
    root = data_root(c.tmp)
    _write_tr(seq01(root), _scaled)
    return Case("viz", viz_args(root), ("calib.txt",), VIZ_OUT)


@case
def case_data_calib_tr_shear_det_one(c: Ctx) -> Case:
    root = data_root(c.tmp)
    _write_tr(seq01(root), _sheared)
    return Case("eval", eval_args(root, c.ckpt), ("calib.txt",), EVAL_OUT)


@case
def case_data_calib_missing(c: Ctx) -> Case:
    root = data_root(c.tmp)
    (seq01(root) / "calib.txt").unlink()
    return Case("infer", infer_args(root, c.ckpt), ("calib.txt",), INFER_OUT)


@case
def case_data_calib_no_tr_line(c: Ctx) -> Case:
    root = data_root(c.tmp)
    write_calib(seq01(root) / "calib.txt", {"P0": np.eye(4)[:3], "P1": np.eye(4)[:3]})
    return Case("viz", viz_args(root), ("calib.txt", "Tr"), VIZ_OUT)


@case
def case_data_velodyne_missing(c: Ctx) -> Case:
    root = data_root(c.tmp)
    shutil.rmtree(seq01(root) / "velodyne")
    return Case("viz", viz_args(root), ("velodyne",), VIZ_OUT)


@case
def case_data_one_scan_window_t3(c: Ctx) -> Case:
    # The batch tools index windows of T=3 scans: a 1-scan sequence is refused as shorter than
    # the window (padding at a sequence start applies to positions 0, 1 of longer sequences).
    root = data_root(c.tmp, scans_01=1)
    return Case("viz", viz_args(root, "windows=[0]"), ("sequences/01",), VIZ_OUT)


@case
def case_data_one_scan_stream_t3(c: Ctx) -> Case:
    # Streaming pads the missing past scans with the earliest one: a 1-scan sequence is valid.
    root = data_root(c.tmp, scans_01=1)

    def check(_: subprocess.CompletedProcess[str]) -> None:
        label = c.tmp / "pred" / "sequences" / "01" / "predictions" / "000000.label"
        assert label.is_file() and label.stat().st_size == 4 * 100

    return Case("infer", infer_args(root, c.ckpt), expect="ok", check=check)


@case
def case_data_root_without_sequences(c: Ctx) -> Case:
    root = c.tmp / "empty_root"
    root.mkdir()
    return Case("train", train_args(root), ("empty_root", "sequences"), TRAIN_OUT)


# ----------------------------------------------------------------------------- grid


@case
def case_grid_reversed_x_range(c: Ctx) -> Case:
    root = data_root(c.tmp)
    return Case("viz", viz_args(root, "data.grid.x_range=[10,0]"), ("x_range",), VIZ_OUT)


@case
def case_grid_zero_resolution(c: Ctx) -> Case:
    root = data_root(c.tmp)
    args = train_args(root, "data.grid.resolution=0")
    return Case("train", args, ("resolution",), TRAIN_OUT)


@case
def case_grid_not_divisible_by_stride(c: Ctx) -> Case:
    root = data_root(c.tmp)
    # through training: evaluation takes the checkpoint's grid, whatever the command line says
    args = train_args(root, "data.grid.x_range=[0.0,10.0]", "data.grid.resolution=0.1")
    return Case("train", args, ("stride",), TRAIN_OUT)


# ----------------------------------------------------------------------------- checkpoints


class Payload:
    """Unpickling this opens ``marker`` for writing, which creates it: proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (self.marker, "w"))


def write_payload(path: Path, marker: Path) -> Path:
    """A torch file shaped like a checkpoint whose unpickling (``weights_only=False``) runs
    :class:`Payload`."""
    torch.save({"state_dict": {}, "hyper_parameters": {}, "payload": Payload(marker)}, path)
    return path


@dataclass(frozen=True)
class BadCkpt:
    """A bad checkpoint file, what its error must name, and a check that nothing ran."""

    path: Path
    names: tuple[str, ...]
    check: Callable[[], None] = lambda: None


def _absent(marker: Path) -> Callable[[], None]:
    def check() -> None:
        assert not marker.exists(), f"{marker} was written: the checkpoint ran code"

    return check


def _crafted(tmp: Path, src: Path, name: str, edit: Callable[[dict[str, Any]], Any]) -> Path:
    """A copy of the real checkpoint ``src`` with ``edit`` applied to its stored model config."""
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    edit(ckpt["hyper_parameters"]["config"]["model"])
    path = tmp / name
    torch.save(ckpt, path)
    return path


def _motion(model: dict[str, Any]) -> dict[str, Any]:
    node: dict[str, Any] = model["tasks"]["motion"]
    return node


BAD_CKPTS: dict[str, Callable[[Path, Path], BadCkpt]] = {}


def bad_ckpt(fn: Callable[[Path, Path], BadCkpt]) -> Callable[[Path, Path], BadCkpt]:
    BAD_CKPTS[fn.__name__.removeprefix("ckpt_")] = fn
    return fn


@bad_ckpt
def ckpt_missing(tmp: Path, src: Path) -> BadCkpt:
    return BadCkpt(tmp / "missing.ckpt", ("missing.ckpt",))


@bad_ckpt
def ckpt_truncated(tmp: Path, src: Path) -> BadCkpt:
    data = src.read_bytes()
    path = tmp / "truncated.ckpt"
    path.write_bytes(data[: len(data) // 2])
    return BadCkpt(path, (path.name,))


@bad_ckpt
def ckpt_random_bytes(tmp: Path, src: Path) -> BadCkpt:
    path = tmp / "random.ckpt"
    path.write_bytes(np.random.default_rng(0).bytes(64 * 1024))
    return BadCkpt(path, (path.name,))


@bad_ckpt
def ckpt_foreign_torch_file(tmp: Path, src: Path) -> BadCkpt:
    path = tmp / "foreign.ckpt"
    torch.save({"weights": torch.zeros(4, 4)}, path)
    return BadCkpt(path, (path.name,))


@bad_ckpt
def ckpt_pickled_list(tmp: Path, src: Path) -> BadCkpt:
    path = tmp / "list.ckpt"
    torch.save([1, 2], path)
    return BadCkpt(path, (path.name,))


@bad_ckpt
def ckpt_no_state_dict(tmp: Path, src: Path) -> BadCkpt:
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    del ckpt["state_dict"]
    path = tmp / "no_state.ckpt"
    torch.save(ckpt, path)
    return BadCkpt(path, (path.name, "state_dict"))


@bad_ckpt
def ckpt_other_architecture(tmp: Path, src: Path) -> BadCkpt:
    def edit(model: dict[str, Any]) -> None:
        _motion(model)["head"]["encoder_widths"] = [16, 16, 32]  # the weights are [8, 8, 16]

    path = _crafted(tmp, src, "other_arch.ckpt", edit)
    return BadCkpt(path, (path.name, "do not fit"))


@bad_ckpt
def ckpt_sec_copyfile_model(tmp: Path, src: Path) -> BadCkpt:
    victim, marker = tmp / "secret.txt", tmp / "stolen.txt"
    victim.write_text("secret\n")

    def edit(model: dict[str, Any]) -> None:
        model.clear()
        model.update({"_target_": "shutil.copyfile", "src": str(victim), "dst": str(marker)})

    path = _crafted(tmp, src, "sec_copyfile.ckpt", edit)
    return BadCkpt(path, (path.name, "shutil.copyfile"), _absent(marker))


@bad_ckpt
def ckpt_sec_open_head(tmp: Path, src: Path) -> BadCkpt:
    victim = tmp / "victim.txt"
    victim.write_text("precious\n")

    def edit(model: dict[str, Any]) -> None:
        _motion(model)["head"] = {"_target_": "builtins.open", "file": str(victim), "mode": "w"}

    def check() -> None:
        assert victim.read_text() == "precious\n", "builtins.open(mode='w') truncated the victim"

    path = _crafted(tmp, src, "sec_open.ckpt", edit)
    return BadCkpt(path, (path.name, "builtins.open"), check)


@bad_ckpt
def ckpt_sec_torch_load_loss(tmp: Path, src: Path) -> BadCkpt:
    marker = tmp / "unpickled.txt"
    payload = write_payload(tmp / "payload.pt", marker)

    def edit(model: dict[str, Any]) -> None:
        _motion(model)["losses"]["ce"] = {
            "_target_": "torch.load",
            "f": str(payload),
            "weights_only": False,
        }

    path = _crafted(tmp, src, "sec_torch_load.ckpt", edit)
    return BadCkpt(path, (path.name, "torch.load"), _absent(marker))


@bad_ckpt
def ckpt_sec_bevmtl_file_writer(tmp: Path, src: Path) -> BadCkpt:
    marker = tmp / "written.txt"

    def edit(model: dict[str, Any]) -> None:
        model.clear()
        model.update(
            {"_target_": "bevmtl.fileio.atomic_write_text", "path": str(marker), "text": "x"}
        )

    path = _crafted(tmp, src, "sec_fileio.ckpt", edit)
    return BadCkpt(path, (path.name, "bevmtl.fileio.atomic_write_text"), _absent(marker))


@bad_ckpt
def ckpt_sec_os_system_list_item(tmp: Path, src: Path) -> BadCkpt:
    marker = tmp / "system_list.txt"

    def edit(model: dict[str, Any]) -> None:
        node = {"_target_": "os.system", "command": f"touch {marker}"}
        _motion(model)["head"]["encoder_widths"] = [node, 8, 16]

    path = _crafted(tmp, src, "sec_system_list.ckpt", edit)
    return BadCkpt(path, (path.name, "os.system"), _absent(marker))


@bad_ckpt
def ckpt_sec_args_entry(tmp: Path, src: Path) -> BadCkpt:
    victim, marker = tmp / "secret.txt", tmp / "copied.txt"
    victim.write_text("secret\n")

    def edit(model: dict[str, Any]) -> None:
        ce = _motion(model)["losses"]["ce"]
        ce["_args_"] = [{"_target_": "shutil.copyfile", "_args_": [str(victim), str(marker)]}]

    path = _crafted(tmp, src, "sec_args.ckpt", edit)
    return BadCkpt(path, (path.name, "shutil.copyfile"), _absent(marker))


@bad_ckpt
def ckpt_sec_partial_task(tmp: Path, src: Path) -> BadCkpt:
    marker = tmp / "partial.txt"

    def edit(model: dict[str, Any]) -> None:
        model["tasks"]["motion"] = {
            "_target_": "os.system",
            "_partial_": True,
            "command": f"touch {marker}",
        }

    path = _crafted(tmp, src, "sec_partial.ckpt", edit)
    return BadCkpt(path, (path.name, "os.system"), _absent(marker))


@bad_ckpt
def ckpt_sec_oc_create_interpolation(tmp: Path, src: Path) -> BadCkpt:
    marker = tmp / "interpolated.txt"

    def edit(model: dict[str, Any]) -> None:
        text = "${oc.create:{_target_: os.system, command: 'touch " + str(marker) + "'}}"
        _motion(model)["head"]["residual"] = text

    path = _crafted(tmp, src, "sec_interp.ckpt", edit)
    return BadCkpt(path, (path.name, "oc.create"), _absent(marker))


@bad_ckpt
def ckpt_untrusted_identity(tmp: Path, src: Path) -> BadCkpt:
    def edit(model: dict[str, Any]) -> None:
        model.clear()
        model["_target_"] = "torch.nn.Identity"

    path = _crafted(tmp, src, "identity.ckpt", edit)
    return BadCkpt(path, (path.name, "torch.nn.Identity"))


#: Which CLI reads which bad checkpoint (every checkpoint reader gets several).
CKPT_ROUTES = {
    "missing": "eval",
    "truncated": "export",
    "random_bytes": "viz",
    "foreign_torch_file": "infer",
    "pickled_list": "eval",
    "no_state_dict": "export",
    "other_architecture": "viz",
    "sec_copyfile_model": "eval",
    "sec_open_head": "export",
    "sec_torch_load_loss": "infer",
    "sec_bevmtl_file_writer": "viz",
    "sec_os_system_list_item": "eval",
    "sec_args_entry": "export",
    "sec_partial_task": "infer",
    "sec_oc_create_interpolation": "viz",
    "untrusted_identity": "infer",
}
_CKPT_FORBIDDEN = {"eval": EVAL_OUT, "export": EXPORT_OUT, "viz": VIZ_OUT, "infer": INFER_OUT}


def _ckpt_case(kind: str, cmd: str) -> Callable[[Ctx], Case]:
    def build(c: Ctx) -> Case:
        root = data_root(c.tmp)
        bad = BAD_CKPTS[kind](c.tmp, c.ckpt)
        args = {
            "eval": lambda: eval_args(root, bad.path),
            "export": lambda: export_args(root, bad.path),
            "viz": lambda: viz_args(root, f"ckpt_path={bad.path}"),
            "infer": lambda: infer_args(root, bad.path),
        }[cmd]()
        return Case(cmd, args, bad.names, _CKPT_FORBIDDEN[cmd], check=lambda _: bad.check())

    return build


for _kind, _cmd in CKPT_ROUTES.items():
    CASES[f"ckpt_{_kind}_{_cmd}"] = _ckpt_case(_kind, _cmd)


@case
def case_ckpt_trusted_target_then_do_not_fit_eval(c: Ctx) -> Case:
    # the operator allows torch.nn.Identity: it is built, and then its (no) weights do not fit
    root = data_root(c.tmp)
    bad = ckpt_untrusted_identity(c.tmp, c.ckpt)
    args = eval_args(root, bad.path, "trusted_targets=[torch.nn.Identity]")
    return Case("eval", args, (bad.path.name, "do not fit"), EVAL_OUT)


# ----------------------------------------------------------------------------- resume


class _Server:
    """A local HTTP server (127.0.0.1, a free port) serving ``payload``; records requests."""

    def __init__(self, payload: bytes) -> None:
        self.requests: list[str] = []
        requests = self.requests

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                requests.append(f"GET {self.path}")
                self.send_response(200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            def do_HEAD(self) -> None:
                requests.append(f"HEAD {self.path}")
                self.send_response(200)
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                """Log nothing: the requests are recorded in ``requests`` instead."""

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.timeout = 5
        name = f"resume-{os.getpid()}-{id(self):x}.ckpt"
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/{name}"
        self.thread = threading.Thread(
            target=self.httpd.serve_forever, kwargs={"poll_interval": 0.1}, daemon=True
        )
        self.thread.start()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=10)


@case
def case_resume_pickle_payload(c: Ctx) -> Case:
    root = data_root(c.tmp)
    marker = c.tmp / "resumed_payload.txt"
    path = write_payload(c.tmp / "payload.ckpt", marker)
    args = train_args(root, f"ckpt_path={path}")
    return Case("train", args, ("payload.ckpt",), TRAIN_OUT, check=lambda _: _absent(marker)())


@case
def case_resume_url_refused(c: Ctx) -> Case:
    root = data_root(c.tmp)
    marker = c.tmp / "downloaded_payload.txt"
    server = _Server(write_payload(c.tmp / "served.ckpt", marker).read_bytes())

    def check(_: subprocess.CompletedProcess[str]) -> None:
        assert server.requests == [], f"the URL was fetched: {server.requests}"
        _absent(marker)()

    args = train_args(root, f"ckpt_path='{server.url}'")
    forbidden = (*TRAIN_OUT, "torch_home/**/*.ckpt")  # nothing downloaded
    return Case("train", args, ("ckpt_path",), forbidden, check=check, cleanup=server.stop)


@case
def case_resume_url_allowed_still_weights_only(c: Ctx) -> Case:
    # ckpt_allow_url=true fetches the file; what it serves is still read as untrusted data
    root = data_root(c.tmp)
    marker = c.tmp / "downloaded_payload.txt"
    server = _Server(write_payload(c.tmp / "served.ckpt", marker).read_bytes())

    def check(_: subprocess.CompletedProcess[str]) -> None:
        assert any(r.startswith("GET") for r in server.requests), "ckpt_allow_url: no download"
        _absent(marker)()

    args = train_args(root, f"ckpt_path='{server.url}'", "ckpt_allow_url=true")
    return Case("train", args, ("ckpt_path",), TRAIN_OUT, check=check, cleanup=server.stop)


@case
def case_resume_other_architecture(c: Ctx) -> Case:
    root = data_root(c.tmp)
    args = train_args(root, f"ckpt_path={c.ckpt}", "tasks.motion.head.encoder_widths=[16,16,32]")
    return Case("train", args, ("ckpt_path",), TRAIN_OUT)


# ----------------------------------------------------------------------------- config


@case
def case_config_max_epochs_not_a_number(c: Ctx) -> Case:
    args = train_args(data_root(c.tmp), "trainer.max_epochs=abc")
    return Case("train", args, ("max_epochs",), TRAIN_OUT)


@case
def case_config_batch_size_not_a_number(c: Ctx) -> Case:
    args = train_args(data_root(c.tmp), "data.batch_size=abc")
    return Case("train", args, ("batch_size",), TRAIN_OUT)


@case
def case_config_lr_not_a_number(c: Ctx) -> Case:
    args = train_args(data_root(c.tmp), "optimizer.lr=fast")
    return Case("train", args, ("lr",), TRAIN_OUT)


@case
def case_config_eval_unknown_split(c: Ctx) -> Case:
    args = eval_args(data_root(c.tmp), c.ckpt, "split=nope")
    return Case("eval", args, ("split", "nope"), EVAL_OUT)


@case
def case_config_eval_missing_ckpt_path(c: Ctx) -> Case:
    args = [*cli_data_args(data_root(c.tmp)), "hydra.run.dir=out"]
    return Case("eval", args, ("ckpt_path",), EVAL_OUT)


@case
def case_config_progress_bar_off_trains(c: Ctx) -> Case:
    # a valid setting: the default callbacks hold a progress bar, which must not clash with it
    args = train_args(data_root(c.tmp), "trainer.enable_progress_bar=false")

    def check(_: subprocess.CompletedProcess[str]) -> None:
        assert (c.tmp / "out" / "checkpoints" / "last.ckpt").is_file()

    return Case("train", args, expect="ok", check=check)


# ----------------------------------------------------------------------------- export / manifest


def _manifest(directory: Path) -> Path:
    """A valid ``manifest.json`` for the checkpoint's grid whose fp32 ONNX file is not there."""
    from bevmtl.data.bev import BEVEncoder
    from bevmtl.export.graph import GraphIO, TensorSpec
    from bevmtl.export.manifest import build_manifest, write_manifest
    from bevmtl.geometry import BEVGrid

    grid = BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), resolution=0.2)
    io = GraphIO(
        tuple(TensorSpec(f"bev_t{k}", (1, 3, 64, 64)) for k in range(3)),
        (TensorSpec("motion_logits", (1, 2, 64, 64), "float32", "motion", "logits"),),
    )
    manifest = build_manifest(
        io=io,
        encoder=BEVEncoder(grid=grid),
        num_frames=3,
        classes={},
        opset=17,
        ir_version=8,
        exporter="torchscript",
        checkpoint=None,
        checkpoint_sha256=None,
        target={"name": "cpu"},
        variants={"fp32": {"file": "model_fp32.onnx", "sha256": "0" * 64, "size_mb": 1.0}},
    )
    return write_manifest(directory, manifest)


def _infer_export(root: Path, export: Path) -> list[str]:
    return ["--export", str(export), "--sequence", str(seq01(root)), "--out", "pred"]


@case
def case_manifest_missing(c: Ctx) -> Case:
    export = c.tmp / "export"
    export.mkdir()
    return Case("infer", _infer_export(data_root(c.tmp), export), ("manifest.json",), INFER_OUT)


@case
def case_manifest_bad_json(c: Ctx) -> Case:
    export = c.tmp / "export"
    export.mkdir()
    (export / "manifest.json").write_text('{"format_version": 1, "grid": ')
    return Case("infer", _infer_export(data_root(c.tmp), export), ("manifest.json",), INFER_OUT)


@case
def case_manifest_onnx_file_missing(c: Ctx) -> Case:
    export = c.tmp / "export"
    _manifest(export)
    args = _infer_export(data_root(c.tmp), export)
    return Case("infer", args, ("model_fp32.onnx",), INFER_OUT)


# ----------------------------------------------------------------------------- infer policies


def summary_text(out: Path) -> str:
    """The text of the summary file(s) ``bevmtl-infer`` wrote under ``out``."""
    files = sorted(p for p in out.rglob("*") if p.is_file() and "summary" in p.name.lower())
    assert files, f"no summary file under {out}: {sorted(p.name for p in out.rglob('*'))}"
    return "\n".join(p.read_text() for p in files)


def _corrupt_middle(c: Ctx) -> Path:
    root = data_root(c.tmp)
    _truncate(seq01(root) / "velodyne" / "000002.bin", 5)
    return root


@case
def case_infer_corrupt_scan_stops(c: Ctx) -> Case:
    root = _corrupt_middle(c)
    preds = c.tmp / "pred" / "sequences" / "01" / "predictions"

    def check(_: subprocess.CompletedProcess[str]) -> None:
        assert not (preds / "000002.label").exists()
        text = summary_text(c.tmp / "pred").lower()
        assert "incomplete" in text or re.search(r'"complete(d)?"\s*:\s*false', text), text

    forbidden = ("pred/**/000002.label", "pred/**/000003.label", "pred/**/000004.label")
    return Case("infer", infer_args(root, c.ckpt), ("000002.bin",), forbidden, check=check)


@case
def case_infer_corrupt_scan_skipped(c: Ctx) -> Case:
    root = _corrupt_middle(c)
    preds = c.tmp / "pred" / "sequences" / "01" / "predictions"

    def check(_: subprocess.CompletedProcess[str]) -> None:
        assert sorted(p.name for p in preds.glob("*.label")) == [
            f"{i:06d}.label" for i in (0, 1, 3, 4)
        ]
        for p in preds.glob("*.label"):
            assert p.stat().st_size == 4 * 100
        assert "000002" in summary_text(c.tmp / "pred")

    args = infer_args(root, c.ckpt, "--on-error", "skip")
    return Case("infer", args, expect="ok", check=check)


# ----------------------------------------------------------------------------- synth


@case
def case_synth_frames_12_moving_or_error(c: Ctx) -> Case:
    # the default quiet stretch (15 frames) is longer than 12 frames: either the generator still
    # writes moving points, or it says in one line why it cannot
    root = c.tmp / "synth"

    def check(proc: subprocess.CompletedProcess[str]) -> None:
        if proc.returncode == 0:
            for seq in sorted((root / "sequences").iterdir()):
                raw = np.concatenate(
                    [np.fromfile(p, dtype=np.uint32) for p in (seq / "labels").glob("*.label")]
                )
                sem = raw & 0xFFFF
                moving = int(((sem >= 251) & (sem <= 259)).sum())  # raw moving ids
                assert moving > 0, f"{seq}: 12 frames and not one moving point"
        else:
            lines = [line for line in proc.stderr.splitlines() if line.strip()]
            assert proc.returncode == 2, proc.stderr[-3000:]
            assert len(lines) == 1 and lines[0].startswith("bevmtl-synth: error:"), lines
            assert "Traceback" not in proc.stderr

    return Case(
        "synth", [str(root), "--frames", "12", "--no-progress"], expect="either", check=check
    )


@case
def case_synth_existing_root_without_overwrite(c: Ctx) -> Case:
    root = c.tmp / "synth"
    existing = write_sequence(root, "00", num_scans=2, seed=5)
    scan = existing.path / "velodyne" / "000000.bin"
    before = scan.read_bytes()

    def check(_: subprocess.CompletedProcess[str]) -> None:
        assert scan.read_bytes() == before, "the existing data was overwritten"

    args = [str(root), "--frames", "3", "--sequences", "1", "--azimuth", "64", "--no-progress"]
    return Case("synth", args, ("synth",), check=check)


# ----------------------------------------------------------------------------- the tests


def _report(proc: subprocess.CompletedProcess[str]) -> str:
    return f"exit code {proc.returncode}; stderr (last 3000 characters):\n{proc.stderr[-3000:]}"


@pytest.mark.slow  # a process per case (Lightning and the CLI imported in each)
@pytest.mark.parametrize("case_id", list(CASES))
def test_cli_error(
    case_id: str, tmp_path: Path, tiny_lightning_ckpt: Path, cli_process: CLIProcess
) -> None:
    """One catalogue case: one line on stderr, exit 2, the input named, nothing left behind."""
    c = CASES[case_id](Ctx(tmp_path, tiny_lightning_ckpt))
    try:
        proc = run_cli(cli_process, c.cmd, c.args, tmp_path, c.env)
    finally:
        if c.cleanup is not None:
            c.cleanup()
    if c.check is not None:  # first: a payload that ran matters more than the exit code
        try:
            c.check(proc)
        except AssertionError as err:
            raise AssertionError(f"{err}\n{_report(proc)}") from err
    if c.expect == "ok":
        assert proc.returncode == 0, _report(proc)
        assert "Traceback" not in proc.stderr, _report(proc)
    elif c.expect == "error":
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert proc.returncode == 2, _report(proc)
        assert "Traceback" not in proc.stderr, _report(proc)
        assert len(lines) == 1, _report(proc)
        assert lines[0].startswith(f"bevmtl-{c.cmd}: error: "), _report(proc)
        for name in c.names:
            assert name in lines[0], f"{name!r} not named in: {lines[0]}"
    for pattern in c.forbidden:
        left = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.glob(pattern))
        assert not left, f"partial output {pattern}: {left}"
    assert not temp_leftovers(tmp_path), temp_leftovers(tmp_path)


def test_catalogue_size() -> None:
    assert len(CASES) >= 35


@pytest.mark.parametrize("cmd", ["eval", "infer"])
def test_traceback_env_shows_the_traceback(
    cmd: str, tmp_path: Path, cli_process: CLIProcess
) -> None:
    """``BEVMTL_TRACEBACK=1``: the same error with its traceback (for debugging)."""
    root = data_root(tmp_path)
    missing = tmp_path / "missing.ckpt"
    args = eval_args(root, missing) if cmd == "eval" else infer_args(root, missing)
    proc = run_cli(cli_process, cmd, args, tmp_path, {"BEVMTL_TRACEBACK": "1"})
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr, _report(proc)
    assert "CheckpointError" in proc.stderr and "missing.ckpt" in proc.stderr


# ----------------------------------------------------------------------------- Python API


def _api_load_model(path: Path, out: Path) -> None:
    from bevmtl.checkpoint import load_model

    load_model(path)


def _api_from_checkpoint(path: Path, out: Path) -> None:
    from bevmtl.infer import StreamingSegmenter

    StreamingSegmenter.from_checkpoint(path)


def _api_export_checkpoint(path: Path, out: Path) -> None:
    from bevmtl.export.pipeline import export_checkpoint

    # the checkpoint is read and checked before the data module is touched
    export_checkpoint(path, None, out)


APIS = {
    "load_model": _api_load_model,
    "from_checkpoint": _api_from_checkpoint,
    "export_checkpoint": _api_export_checkpoint,
}


@pytest.mark.parametrize("api", list(APIS))
@pytest.mark.parametrize("kind", list(BAD_CKPTS))
def test_python_api_refuses_bad_checkpoints(
    kind: str, api: str, tmp_path: Path, tiny_lightning_ckpt: Path
) -> None:
    from bevmtl.checkpoint import CheckpointError

    bad = BAD_CKPTS[kind](tmp_path, tiny_lightning_ckpt)
    out = tmp_path / "export"
    with pytest.raises(CheckpointError) as err:
        APIS[api](bad.path, out)
    message = str(err.value)
    assert "\n" not in message
    for name in bad.names:
        assert name in message
    bad.check()
    assert not (out / "manifest.json").exists() and not list(out.glob("*.onnx"))


def test_python_api_trusted_target(tmp_path: Path, tiny_lightning_ckpt: Path) -> None:
    """``trusted=`` lets an operator allow a target; the weights then still have to fit."""
    from bevmtl.checkpoint import CheckpointError, load_model

    bad = ckpt_untrusted_identity(tmp_path, tiny_lightning_ckpt)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_model(bad.path, trusted=["torch.nn.Identity"])


def test_manifest_fixture_is_valid(tmp_path: Path) -> None:
    """The crafted manifest of ``manifest_onnx_file_missing`` reads: only its file is missing."""
    from bevmtl.export.manifest import read_manifest

    manifest = read_manifest(_manifest(tmp_path))
    assert json.loads((tmp_path / "manifest.json").read_text())["variants"]["fp32"]
    assert manifest["num_frames"] == 3
