"""Fixtures of the bev_semseg plugin's tests (nothing is imported from bevmtl's own tests)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

from bev_semseg_testing import TINY_TRAIN, failure, run_cli


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two synthetic sequences of 6 scans (``00`` train, ``01`` val/test) in the
    SemanticKITTI layout, written by bevmtl's generator (raw SemanticKITTI ids)."""
    from bevmtl.data.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("bev_semseg_synth")
    cfg = SynthConfig(num_sequences=2, num_frames=6, num_azimuth=600, quiet_stretches=0, seed=3)
    generate_dataset(root, cfg)
    return root


@pytest.fixture(scope="session")
def trained_run(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder of a real ``bevmtl-train`` of the three-task model on ``tiny_root``
    (``checkpoints/last.ckpt``, ``metrics.json``); fails the tests that use it if training
    fails."""
    work = tmp_path_factory.mktemp("bev_semseg_train")
    proc = run_cli("train", [f"data.root={tiny_root}", *TINY_TRAIN, "hydra.run.dir=run"], work)
    assert proc.returncode == 0, failure(proc)
    run = work / "run"
    assert (run / "checkpoints" / "last.ckpt").is_file(), failure(proc)
    return run


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread for tiny tensors (a second thread only waits on a busy machine)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def compose_train():
    """``compose_train(overrides) -> DictConfig``: bevmtl's ``train`` config composed through
    Hydra's compose API (the plugin's search path included), resolvers registered."""
    from bevmtl.config import register_resolvers
    from hydra import compose, initialize_config_module

    register_resolvers()

    def make(overrides: Sequence[str], name: str = "train"):
        with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
            return compose(name, ["paths.output_dir=.", *overrides])

    return make
