"""Shared fixtures: the real KITTI files in ../shared/data, tiny synthetic sequences, composed
configs of the tiny training, a trained tiny checkpoint, the config-group cases, CLI helpers."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    velo_to_cam_poses,
    write_calib,
    write_label,
    write_poses,
    write_scan,
)

if TYPE_CHECKING:
    from omegaconf import DictConfig

    from bevmtl.data.datamodule import BEVDataModule

#: ``../shared/data`` beside the repository (absent in a user's clone).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SHARED_DATA_MISSING = "../shared/data not present: real-data tests need the shared KITTI fixtures"

#: Raw semantic ids drawn for synthetic points: ignored (0, 1), static (9, 40, 50), moving.
SYNTHETIC_SEMANTIC_IDS = np.array([0, 1, 9, 40, 50, 252, 254], dtype=np.uint16)


def require_shared_data() -> Path:
    """``../shared/data``, or skip the calling test when it is not there."""
    if not SHARED_DATA.is_dir():
        pytest.skip(SHARED_DATA_MISSING)
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared real-data folder (KITTI seq 00 scans, mmdet3d SemanticKITTI sample)."""
    return require_shared_data()


@pytest.fixture(scope="session")
def composite(
    shared_data: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, dict[str, Any]]:
    """A real-scan composite (``build_real_composite``) of 2 sequences with walking persons and
    their 2 twins without (seed 5), built once: its root and ``composite.json``."""
    from bevmtl.data.real_composite import build_real_composite

    root = tmp_path_factory.mktemp("composite") / "real_composite"
    info = build_real_composite(root, shared_data, seed=5, num_sequences=2)
    return root, info


def lidar_pose(i: int) -> npt.NDArray[np.float64]:
    """Made-up LiDAR pose of scan ``i``: per scan 0.7 m forward, 0.05 m left, 0.01 rad yaw."""
    yaw = 0.01 * i
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = [0.7 * i, 0.05 * i, 0.0]
    return pose


@dataclass(frozen=True)
class SyntheticSequence:
    """What ``make_sequence`` wrote, to compare the readers against.

    Attributes:
        path: the sequence folder ``root/sequences/NN``.
        frame_ids: file numbers of the scans.
        points: per scan ``(N, 4) float32`` as written.
        semantic / instance: per scan ``(N,) uint16`` as written (empty lists without labels).
        poses_velo: ``(F, 4, 4)`` LiDAR poses of every line written to poses.txt.
    """

    path: Path
    frame_ids: tuple[int, ...]
    points: list[npt.NDArray[np.float32]]
    semantic: list[npt.NDArray[np.uint16]]
    instance: list[npt.NDArray[np.uint16]]
    poses_velo: npt.NDArray[np.float64]


MakeSequence = Callable[..., SyntheticSequence]


def write_sequence(
    root: Path,
    name: str = "00",
    num_scans: int = 5,
    num_points: int = 100,
    labels: bool = True,
    frame_ids: Sequence[int] | None = None,
    seed: int = 0,
) -> SyntheticSequence:
    """Write a small SemanticKITTI sequence ``root/sequences/<name>`` with the module's writers.

    ``frame_ids`` (default ``0..num_scans-1``) are the scan file numbers; poses.txt gets one line
    per number up to the largest, as in a cropped real sequence.
    """
    rng = np.random.default_rng(seed)
    ids = tuple(range(num_scans)) if frame_ids is None else tuple(frame_ids)
    seq = root / "sequences" / name
    poses_velo = np.stack([lidar_pose(i) for i in range(max(ids) + 1)])
    points, semantic, instance = [], [], []
    for fid in ids:
        pts = np.column_stack(
            [
                rng.uniform(1.0, 40.0, num_points),
                rng.uniform(-15.0, 15.0, num_points),
                rng.uniform(-2.0, 1.0, num_points),
                rng.uniform(0.0, 1.0, num_points),
            ]
        ).astype(np.float32)
        write_scan(seq / "velodyne" / f"{fid:06d}.bin", pts)
        points.append(pts)
        if labels:
            sem = rng.choice(SYNTHETIC_SEMANTIC_IDS, num_points).astype(np.uint16)
            inst = rng.integers(0, 5, num_points).astype(np.uint16)
            write_label(seq / "labels" / f"{fid:06d}.label", sem, inst)
            semantic.append(sem)
            instance.append(inst)
    write_poses(seq / "poses.txt", velo_to_cam_poses(poses_velo, KITTI_TR_SEQ00))
    write_calib(seq / "calib.txt", {"P0": np.eye(4)[:3], "Tr": KITTI_TR_SEQ00})
    return SyntheticSequence(seq, ids, points, semantic, instance, poses_velo)


@pytest.fixture
def make_sequence(tmp_path: Path) -> MakeSequence:
    """Factory ``make_sequence(name="00", num_scans=5, ...)`` writing under ``tmp_path``."""

    def make(**kwargs: object) -> SyntheticSequence:
        kwargs.setdefault("root", tmp_path)
        return write_sequence(**kwargs)  # type: ignore[arg-type]

    return make


@pytest.fixture
def synthetic_sequence(make_sequence: MakeSequence) -> SyntheticSequence:
    """5 labelled scans x 100 points, sequence "00", under ``tmp_path``."""
    return make_sequence()


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic dataset (2 sequences x 6 sparse scans, no quiet stretch), made once.

    Denser traffic than the default (16 parked and 12 moving cars per 100 frames, no clearance
    around the ego) so that 6 scans hold cars and moving cells in the tiny test grids, and no
    sweep motion, so that every box holds exactly the points of its object.
    """
    from bevmtl.data.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(
        num_sequences=2,
        num_frames=6,
        num_azimuth=600,
        quiet_stretches=0,
        seed=3,
        num_parked_cars=16,
        num_moving_cars=12,
        car_clearance=0.0,
        sweep_motion=False,
    )
    generate_dataset(root, cfg)
    return root


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread for a module of tiny-tensor tests: a second thread only waits when
    the machine is busy (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


#: Hydra data overrides matching ``tiny_lightning_ckpt``'s grid (64 x 64 cells at 0.2 m).
TINY_CLI_GRID = [
    "data.grid.x_range=[0.0,12.8]",
    "data.grid.y_range=[-6.4,6.4]",
    "data.grid.resolution=0.2",
]
#: Hydra overrides of the smallest ``bevmtl-train`` run (add ``data.root=...``).
TINY_CLI_TRAIN = [
    "data.splits={train:['00'],val:['01'],test:['01']}",
    *TINY_CLI_GRID,
    "data.min_moving_points=0",
    "data.batch_size=2",
    "tasks.motion.head.encoder_widths=[8,8,16]",
    "tasks.motion.head.joint_widths=[16,16,16,16]",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=1",
    "trainer.limit_val_batches=1",
    "test_after_fit=false",
    "logger=none",
]


@pytest.fixture(scope="session")
def tiny_lightning_ckpt(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``last.ckpt`` of a real ``bevmtl-train`` run (a subprocess, 1 epoch of 1 batch) on
    ``tiny_root``: a full Lightning checkpoint (optimizer and loop states), so it also resumes."""
    import subprocess
    import sys

    out = tmp_path_factory.mktemp("lightning_ckpt")
    env = cli_env()
    argv = [sys.executable, "-m", "bevmtl.cli.train", f"data.root={tiny_root}", *TINY_CLI_TRAIN]
    proc = subprocess.run(
        [*argv, "hydra.run.dir=run"], cwd=out, env=env, capture_output=True, text=True, timeout=300
    )
    ckpt = out / "run" / "checkpoints" / "last.ckpt"
    assert proc.returncode == 0 and ckpt.is_file(), proc.stderr[-3000:]
    return ckpt


@pytest.fixture
def occupancy_segmenter() -> Callable[..., object]:
    """Factory ``occupancy_segmenter(encoder=None, num_frames=3)``: a ``StreamingSegmenter``
    whose stand-in network calls a cell moving exactly where frame t has a point (its
    ``log_density`` channel > 0), so every finite in-grid point of a scan is predicted moving
    and every other point static: a hand-checkable rule for the data-path tests."""
    from bevmtl.data.bev import BEVEncoder
    from bevmtl.export.graph import GraphIO, TensorSpec
    from bevmtl.infer import StreamingSegmenter

    class OccupancyBackend:
        name = "occupancy"
        precision = "fp32"

        def __init__(self, encoder: BEVEncoder, num_frames: int) -> None:
            c, (h, w) = encoder.num_channels, encoder.grid.shape
            inputs = tuple(TensorSpec(f"bev_t{k}", (1, c, h, w)) for k in range(num_frames))
            logits = TensorSpec("motion_logits", (1, 2, h, w), task="motion", key="logits")
            self.io = GraphIO(inputs, (logits,))
            self.density = list(encoder.channels).index("log_density")

        def run(self, frames: npt.NDArray[np.float32]) -> dict[str, npt.NDArray[np.float32]]:
            occupied = frames[0, self.density] > 0
            out = np.zeros((1, 2, *occupied.shape), dtype=np.float32)
            out[0, 1] = np.where(occupied, 1.0, -1.0)
            return {"motion_logits": out}

    def make(encoder: BEVEncoder | None = None, num_frames: int = 3) -> StreamingSegmenter:
        import torch

        from bevmtl.models.multitask import MultiTaskModel
        from bevmtl.tasks import MotionSegTask

        enc = encoder or BEVEncoder()
        model = MultiTaskModel({"motion": MotionSegTask(torch.nn.Identity())})  # decode only
        return StreamingSegmenter(OccupancyBackend(enc, num_frames), enc, num_frames, model)

    return make


# ----------------------------------------------------------------------------- composed configs
#
# Helpers the test modules share live here, as fixtures (a test module imports no other test
# module). The constant-like ones the CLI tables build their argument lists from at import time
# (TINY_CLI_*, cli_env, merge_overrides, cli_data_args, temp_leftovers) are plain functions.

#: Hydra overrides of the tiny in-process training (``tiny_overrides``; add ``data.root=...``).
#: The first six are the data ones: splits 00 / 01 / 01, the 64 x 64 grid, no frame filter,
#: batch 2.
TINY_TRAIN = (
    "data.splits={train:['00'],val:['01'],test:['01']}",
    *TINY_CLI_GRID,
    "data.min_moving_points=0",
    "data.batch_size=2",
    "tasks.motion.head.encoder_widths=[8,8,16]",
    "tasks.motion.head.joint_widths=[16,16,16,16]",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=2",
    "trainer.limit_test_batches=2",
    "logger=none",
)

ComposeConfig = Callable[[str, Sequence[str], Path], "DictConfig"]


def _compose_config(name: str, overrides: Sequence[str], out: Path) -> DictConfig:
    """``conf/<name>.yaml`` composed with ``overrides`` (Hydra's node included and set, as
    ``@hydra.main`` would), writing to ``out`` (``paths.output_dir``)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose(name, overrides=list(overrides), return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.output_dir = str(out)
    return cfg


def _tiny_train_cfg(root: Path, out: Path, *extra: str) -> DictConfig:
    return _compose_config("train", [f"data.root={root}", *TINY_TRAIN, *extra], out)


def _tiny_datamodule(root: Path) -> BEVDataModule:
    from bevmtl.data.datamodule import BEVDataModule
    from bevmtl.geometry import BEVGrid

    return BEVDataModule(
        str(root),
        splits={"train": ["00"], "val": ["01"]},
        test_split="val",
        grid=BEVGrid(x_range=(0, 12.8), y_range=(-6.4, 6.4), resolution=0.2),
        min_moving_points=0,
    )


def _export_cfg(root: Path, ckpt: Path, out: Path, *extra: str) -> DictConfig:
    return _compose_config(
        "export",
        [
            f"data.root={root}",
            *TINY_TRAIN[:6],
            f"ckpt_path={ckpt}",
            "options.calibration_windows=6",
            "options.parity_windows=3",
            "options.latency_repeat=2",
            "options.threads=1",
            *extra,
        ],
        out,
    )


@pytest.fixture
def tiny_overrides() -> list[str]:
    """``TINY_TRAIN`` as a fresh list: the tiny training's overrides (add ``data.root=...``)."""
    return list(TINY_TRAIN)


@pytest.fixture(scope="session")
def compose_cfg() -> ComposeConfig:
    """``compose_cfg(name, overrides, out)``: ``conf/<name>.yaml`` composed as the CLIs do,
    Hydra's node set, ``paths.output_dir=out``."""
    return _compose_config


def _evaluate_tiny(root: Path, ckpt: Path, out: Path) -> dict[str, Any]:
    from bevmtl.cli.eval import evaluate

    cfg = _compose_config(
        "eval", [f"data.root={root}", *TINY_TRAIN[:6], f"ckpt_path={ckpt}", "split=val"], out
    )
    return dict(evaluate(cfg))


@pytest.fixture(scope="session")
def evaluate_tiny() -> Callable[[Path, Path, Path], dict[str, Any]]:
    """``evaluate_tiny(root, ckpt, out)``: ``bevmtl-eval`` of ``ckpt`` on ``root``'s validation
    split with the tiny training's data overrides, into ``out``; its figures."""
    return _evaluate_tiny


@pytest.fixture(scope="session")
def train_cfg() -> Callable[..., DictConfig]:
    """``train_cfg(root, out, *extra)``: ``conf/train.yaml`` with ``data.root=root``, the
    ``TINY_TRAIN`` overrides and ``extra``."""
    return _tiny_train_cfg


@pytest.fixture(scope="session")
def tiny_datamodule() -> Callable[[Path], BEVDataModule]:
    """``tiny_datamodule(root)``: a ``BEVDataModule`` of ``root`` with the tiny grid (64 x 64 at
    0.2 m), train 00 / val and test 01, no frame filter (not set up)."""
    return _tiny_datamodule


@pytest.fixture(scope="session")
def export_cfg() -> Callable[..., DictConfig]:
    """``export_cfg(root, ckpt, out, *extra)``: ``conf/export.yaml`` for the tiny data and grid
    with fast settings (6 calibration and 3 parity windows, 2 latency calls, 1 thread)."""
    return _export_cfg


@pytest.fixture(scope="session")
def tiny_ckpt(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bevmtl checkpoint (``state_dict`` and ``hyper_parameters``, no Lightning loop states)
    of the ``TINY_TRAIN`` model fitted in process on every window of ``tiny_root`` (80 steps),
    made once per session."""
    import torch

    from bevmtl.cli.train import build_system
    from bevmtl.data.datamodule import collate_windows

    base = tmp_path_factory.mktemp("trained")
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: a second thread only waits on a busy machine
    try:
        dm, module = build_system(_tiny_train_cfg(tiny_root, base / "run"))
        dm.setup("fit")
        samples = [dm.datasets[s][i] for s in ("train", "val") for i in range(len(dm.datasets[s]))]
        task = module.model.tasks["motion"]
        task.set_class_frequencies(dm.class_frequencies())
        opt = torch.optim.AdamW(module.model.parameters(), lr=5e-3)
        gen = torch.Generator().manual_seed(0)
        module.model.train()
        for _ in range(80):
            pick = torch.randperm(len(samples), generator=gen)[:4].tolist()
            batch = collate_windows([samples[i] for i in pick])
            loss = sum(task.loss(module.model(batch)["motion"], task.build_targets(batch)).values())
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_num_threads(threads)
    path = base / "tiny.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


def _perturbed_checkpoint(src: Path, out: Path, seed: int = 1, **data: Any) -> Path:
    """``src`` (a bevmtl checkpoint) saved to ``out`` with every convolution kernel scaled
    cell by cell by ``1 + 0.5 N(0, 1)`` (seeded): another model of the same config, e.g. an
    ensemble's second member; ``data`` replaces keys of its stored ``data`` config."""
    import torch

    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    gen = torch.Generator().manual_seed(seed)
    for value in ckpt["state_dict"].values():
        if value.is_floating_point() and value.ndim == 4:
            value.mul_(1.0 + 0.5 * torch.randn(value.shape, generator=gen))
    ckpt["hyper_parameters"]["config"]["data"].update(data)
    torch.save(ckpt, out)
    return out


@pytest.fixture(scope="session")
def perturbed_checkpoint() -> Callable[..., Path]:
    """``perturbed_checkpoint(src, out, seed=1, **data) -> out``: another model of ``src``'s
    config (``_perturbed_checkpoint``)."""
    return _perturbed_checkpoint


# ----------------------------------------------------------------------------- config groups


def _conf_dir() -> Path:
    import bevmtl.conf

    return Path(bevmtl.conf.__file__).parent


#: The package's config folder (``bevmtl.conf``, i.e. ``conf/``).
CONF = _conf_dir()


def _group_cases() -> list[tuple[str, tuple[str, ...]]]:
    """(primary config, overrides) selecting each option of each config group once, and each
    primary config with its defaults."""
    cases: list[tuple[str, tuple[str, ...]]] = [("train", ()), ("eval", ("ckpt_path=x",))]
    cases += [("viz", ()), ("export", ("ckpt_path=x",))]
    for group in sorted(p.name for p in CONF.iterdir() if p.is_dir() and p.name != "hydra"):
        for name in sorted(p.stem for p in (CONF / group).glob("*.yaml")):
            if group == "export":
                cases.append(("export", ("ckpt_path=x", f"export={name}")))
                cases.append(
                    ("train", ("callbacks=export", f"export@callbacks.export.target={name}"))
                )
            elif group == "export_options":  # selected inside export.yaml and callbacks/export
                cases.append(("export", ("ckpt_path=x", f"export_options@options={name}")))
                option = f"export_options@callbacks.export.options={name}"
                cases.append(("train", ("callbacks=export", option)))
            elif group == "loss":
                cases.append(("train", (f"loss@tasks.motion.losses={name}",)))
            elif group == "task":
                cases.append(("train", (f"task=[{name}]", "backbone=bevdetnet")))
            elif group != "paths":
                cases.append(("train", (f"{group}={name}",)))
    for name in sorted(p.stem for p in (CONF / "hydra" / "launcher").glob("*.yaml")):
        # the SLURM launcher reads trainer.num_nodes and trainer.devices (trainer=ddp)
        cases.append(("train", (f"hydra/launcher={name}", "trainer=ddp")))
    return cases


GROUP_CASES = _group_cases()


@pytest.fixture(scope="session")
def group_cases() -> list[tuple[str, tuple[str, ...]]]:
    """Every ``(primary, overrides)`` of ``group_case``."""
    return list(GROUP_CASES)


@pytest.fixture(params=GROUP_CASES, ids=[" ".join([p, *o]) for p, o in GROUP_CASES])
def group_case(request: pytest.FixtureRequest) -> tuple[str, tuple[str, ...]]:
    """One ``(primary config, overrides)`` per option of each config group (a test taking it
    runs once per option: ``tests/test_config_types.py`` type-checks each,
    ``tests/test_configs.py`` builds each)."""
    primary, overrides = request.param
    if any(o.startswith("hparams_search=") for o in overrides):
        pytest.importorskip("hydra_plugins.hydra_optuna_sweeper")
    if any(o.startswith("hydra/launcher=") for o in overrides):
        pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    return primary, overrides


# ----------------------------------------------------------------------------- CLI processes


def cli_env(**extra: str) -> dict[str, str]:
    """The environment of a CLI subprocess: no Hydra full errors, no bevmtl tracebacks."""
    env = {k: v for k, v in os.environ.items() if k not in ("HYDRA_FULL_ERROR", "BEVMTL_TRACEBACK")}
    env.update(extra)
    return env


#: Imported once by the process that CLI runs are forked from (``cli_process``): a ``python -m``
#: of a bevmtl CLI spends 4-5 s of CPU importing these before it reads an argument. Lightning
#: is left out, and so is every module that imports it: at import it gives its loggers a
#: stderr handler of their own unless logging is configured already, so when a CLI imports it
#: (before or after Hydra set up logging) decides what it prints.
CLI_PRELOAD = (
    "pytest",
    "torch",
    "torchmetrics",
    "hydra",
    "omegaconf",
    "bevmtl.models",
    "bevmtl.tasks",
    "bevmtl.checkpoint",
    "bevmtl.cli.common",
)


def _cli_child(
    cmd: str, args: list[str], cwd: str, env: dict[str, str], out: str, err: str
) -> None:
    """In a process forked from the preloaded server: ``python -m bevmtl.cli.<cmd> <args>`` in
    ``cwd`` with exactly ``env``, its stdout and stderr into the files ``out`` and ``err``; the
    exit status is the module's (``SystemExit``), 1 with a traceback for an uncaught error."""
    import runpy
    import sys

    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    for fd, path in ((1, out), (2, err)):
        target = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(target, fd)
        os.close(target)
    module = f"bevmtl.cli.{cmd}"
    sys.modules.pop(module, None)  # as under ``python -m``, the module runs fresh as __main__
    sys.argv = ["-m", *args]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


@dataclass
class CLIProcess:
    """Run a bevmtl CLI as its own process, as ``python -m bevmtl.cli.<cmd>`` would: its own
    working directory, environment, exit status, stdout and stderr. Where the platform can
    (``forkserver``), the process is forked from a server that has imported ``CLI_PRELOAD``,
    which saves each run the imports; else it is a plain subprocess."""

    scratch: Path

    def __post_init__(self) -> None:
        import multiprocessing

        self._ctx = None
        if "forkserver" in multiprocessing.get_all_start_methods():
            self._ctx = multiprocessing.get_context("forkserver")
            self._ctx.set_forkserver_preload(list(CLI_PRELOAD))
        self._runs = 0

    def __call__(
        self, cmd: str, args: Sequence[str], cwd: Path, env: dict[str, str], timeout: float = 300
    ) -> subprocess.CompletedProcess[str]:
        argv = [sys.executable, "-m", f"bevmtl.cli.{cmd}", *args]
        if self._ctx is None:
            return subprocess.run(
                argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
            )
        self._runs += 1
        out, err = (self.scratch / f"{self._runs}.{name}" for name in ("stdout", "stderr"))
        proc = self._ctx.Process(
            target=_cli_child, args=(cmd, list(args), str(cwd), dict(env), str(out), str(err))
        )
        proc.start()
        proc.join(timeout)
        if proc.is_alive():
            proc.kill()
            proc.join()
            raise subprocess.TimeoutExpired(argv, timeout)
        code = proc.exitcode
        assert code is not None
        stdout, stderr = (
            p.read_text("utf-8", errors="replace") if p.exists() else "" for p in (out, err)
        )
        return subprocess.CompletedProcess(argv, code, stdout, stderr)


@pytest.fixture(scope="session")
def cli_process(tmp_path_factory: pytest.TempPathFactory) -> CLIProcess:
    """``CLIProcess``: bevmtl CLIs as processes of their own, without the import time of each."""
    return CLIProcess(tmp_path_factory.mktemp("cli_process"))


def merge_overrides(base: Sequence[str], *extra: str) -> list[str]:
    """Hydra overrides ``base`` with ``extra`` appended; an ``extra`` key replaces the base one."""
    keys = {e.split("=", 1)[0] for e in extra}
    return [b for b in base if b.split("=", 1)[0] not in keys] + list(extra)


def cli_data_args(root: Path, *extra: str) -> list[str]:
    """Hydra data overrides of a CLI run: ``root`` as real data (never the synthetic
    generator), ``tiny_lightning_ckpt``'s grid, no workers."""
    base = [
        "data=semantickitti",
        f"data.root={root}",
        "data.num_workers=0",
        "data.pin_memory=false",
        *TINY_CLI_TRAIN[:6],  # splits 00 / 01 / 01, grid, no frame filter, batch 2
    ]
    return merge_overrides(base, *extra)


def temp_leftovers(root: Path) -> list[Path]:
    """Temporary files or folders of ``bevmtl.fileio`` (``.<name>.*.tmp*``, ``.<name>.old-*``)."""
    return sorted(p for p in root.rglob(".*") if re.match(r"^\..+\.(.*\.tmp.*|old-\d+)$", p.name))
