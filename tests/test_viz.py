"""Pictures: pixels of constructed inputs, bevmtl-viz end to end, the TensorBoard callback."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN

from bevmtl.data.labels import IGNORE, MOVING, STATIC
from bevmtl.models.residual import ResidualLayer
from bevmtl.viz import (
    ERROR_COLOURS,
    MASK_COLOURS,
    box_corners,
    error_rgb,
    frames_rgb,
    mask_rgb,
    render_panels,
    residual_gray,
    upscale,
)

H, W = 6, 4  # rows along x (forward), columns along y (left)


def test_frames_current_frame_is_red_and_forward_is_up():
    bev = np.zeros((3, 3, H, W), dtype=np.float32)
    bev[0, 0, 5, 0] = 1.0  # frame t: far ahead (last row = largest x), rightmost column (min y)
    bev[1, 0, 0, 3] = 0.5  # frame t-1: close, leftmost column (max y)
    img = frames_rgb(bev)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    # forward up: the largest x is the top image row; +y is the image's left
    r, g, b = img[0, W - 1]
    assert r > 0 and g == 0 and b == 0
    r, g, b = img[H - 1, 0]
    assert r == 0 and g > 0 and b == 0
    assert img.sum() == img[0, W - 1].sum() + img[H - 1, 0].sum()


def test_moving_cell_in_prediction_colour_at_its_place():
    labels = np.full((H, W), IGNORE, dtype=np.uint8)
    labels[4, 1] = MOVING  # x row 4, y column 1
    labels[1, 2] = STATIC
    img = mask_rgb(labels)
    assert tuple(img[H - 1 - 4, W - 1 - 1]) == MASK_COLOURS[MOVING]
    assert tuple(img[H - 1 - 1, W - 1 - 2]) == MASK_COLOURS[STATIC]
    assert (img.reshape(-1, 3) == MASK_COLOURS[IGNORE]).all(axis=1).sum() == H * W - 2


def test_error_overlay_colours():
    labels = np.full((H, W), STATIC, dtype=np.uint8)
    labels[0, 0] = MOVING  # predicted moving -> TP
    labels[0, 1] = MOVING  # missed -> FN
    labels[0, 3] = IGNORE
    pred = np.zeros((H, W), bool)
    pred[0, 0] = pred[2, 2] = pred[0, 3] = True  # (2, 2) is a false positive; (0, 3) ignored
    img = error_rgb(pred, labels)
    at = lambda r, c: tuple(img[H - 1 - r, W - 1 - c])  # noqa: E731
    assert at(0, 0) == ERROR_COLOURS["tp"]
    assert at(0, 1) == ERROR_COLOURS["fn"]
    assert at(2, 2) == ERROR_COLOURS["fp"]
    assert at(3, 3) == ERROR_COLOURS["tn"]
    assert at(0, 3) == (0, 0, 0)
    with pytest.raises(ValueError, match="shape"):
        error_rgb(pred[:2], labels)


def test_residual_picture_static_bright_moving_dark():
    frames = torch.zeros(1, 3, 1, H, W)
    frames[0, :, 0, 1, 1] = 0.8  # a static cell present in every (compensated) frame
    for k in range(3):
        frames[0, k, 0, 3 + k % 2, k] = 0.9  # a moving object at another cell in each frame
    res = ResidualLayer("mul")(frames)[0].numpy()
    img = residual_gray(res[0])
    assert (img[H - 1 - 1, W - 1 - 1] >= 250).all()  # normalised to its maximum: white
    assert tuple(img[H - 1 - 3, W - 1 - 0]) == (0, 0, 0)


def test_box_corners_hand_computed():
    corners = box_corners(np.array([[10.0, 2.0, -1.0, 4.0, 2.0, 1.5, np.pi / 2]]))
    assert corners.shape == (1, 4, 2)
    xs, ys = sorted(set(np.round(corners[0, :, 0], 6))), sorted(set(np.round(corners[0, :, 1], 6)))
    assert xs == [9.0, 11.0] and ys == [0.0, 4.0]  # length now runs along y
    with pytest.raises(ValueError, match="boxes"):
        box_corners(np.zeros((2, 5)))


def test_upscale_and_render_panels(tmp_path: Path):
    from matplotlib import image as mpimg

    from bevmtl.geometry import BEVGrid

    img = mask_rgb(np.zeros((H, W), np.uint8))
    big = upscale(img, min_height=30)
    assert big.shape == (30, 20, 3) and (big[:5, :5] == img[0, 0]).all()
    grid = BEVGrid(x_range=(0, 0.6), y_range=(-0.2, 0.2), resolution=0.1)
    boxes = {"ground truth": np.array([[0.3, 0.0, 0.0, 0.2, 0.2, 0.2, 0.0]])}
    path = render_panels([("a", img), ("b", img)], grid, tmp_path / "p.png", boxes, title="t")
    assert mpimg.imread(path).shape[2] in (3, 4)
    assert not list(tmp_path.glob(".*tmp*"))


def test_bevmtl_viz_end_to_end(
    tiny_root: Path, tmp_path: Path, compose_cfg: Any, train_cfg: Any, tiny_overrides: list[str]
):
    from PIL import Image

    from bevmtl.cli.train import train
    from bevmtl.cli.viz import render

    out = tmp_path / "run"
    train(train_cfg(tiny_root, out, "test_after_fit=false"))
    cfg = compose_cfg(
        "viz",
        [
            f"data.root={tiny_root}",
            *tiny_overrides[:6],
            f"ckpt_path={out / 'checkpoints' / 'last.ckpt'}",
            "windows=[1,3]",
            "animate=true",
        ],
        tmp_path / "viz",
    )
    paths = {p.name for p in render(cfg)}
    assert paths == {
        "fig1_01_000001.png",
        "fig3_01_000001.png",
        "fig1_01_000003.png",
        "fig3_01_000003.png",
        "sequence_01.gif",
    }
    with Image.open(tmp_path / "viz" / "sequence_01.gif") as gif:
        assert gif.n_frames == 6  # every window of the validation sequence
    bad = compose_cfg(
        "viz", [f"data.root={tiny_root}", *tiny_overrides[:6], "windows=[99]"], tmp_path / "v2"
    )
    with pytest.raises(IndexError, match="windows: 99"):
        render(bad)


def test_callback_logs_validation_images_to_tensorboard(
    tiny_root: Path, tmp_path: Path, compose_cfg: Any, tiny_overrides: list[str]
):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from bevmtl.cli.train import train

    out = tmp_path / "run"
    # Lightning's fast_dev_run swaps every logger for a dummy one, so this is the same one-batch
    # run spelt out: one epoch of one training and one validation batch with real loggers.
    overrides = [o for o in tiny_overrides if o != "logger=none"]
    train(
        compose_cfg(
            "train",
            [
                f"data.root={tiny_root}",
                *overrides,
                "trainer.limit_train_batches=1",
                "trainer.limit_val_batches=1",
                "test_after_fit=false",
            ],
            out,
        )
    )
    events = EventAccumulator(str(out / "tensorboard"), size_guidance={"images": 0})
    events.Reload()
    tags = events.Tags()["images"]
    assert len(tags) == 4 and all(t.startswith("val/motion/bev_01_") for t in tags)
    image = events.Images(tags[0])[0]
    assert image.height >= 256 and image.width > image.height


# ----------------------------------------------------------------------------- every task draws


@pytest.fixture(scope="module")
def task_models(
    tiny_root: Path, compose_cfg: Any, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """Untrained tiny models, name -> ``(model, cfg)``: motion segmentation alone (no
    backbone), detection alone (BEVDetNet, every top-3 peak a detection) and both on one
    backbone (``experiment=multitask``)."""
    from bevmtl.config import build

    out = tmp_path_factory.mktemp("task_models")
    no_motion = [o for o in TINY_TRAIN if not o.startswith("tasks.motion")]
    small = [
        "data.cache=false",
        "backbone.widths=[8,8,16,16,16]",
        "tasks.detection.head.hidden_channels=8",
        "tasks.detection.score_threshold=0.0",
        "tasks.detection.top_k=3",
    ]
    root = f"data.root={tiny_root}"
    cfgs = {
        "motion": compose_cfg("train", [root, *TINY_TRAIN], out),
        "detection": compose_cfg("train", ["experiment=bevdetnet", root, *no_motion, *small], out),
        "multitask": compose_cfg("train", ["experiment=multitask", root, *TINY_TRAIN, *small], out),
    }
    models = {}
    for name, cfg in cfgs.items():
        torch.manual_seed(0)
        models[name] = (build(cfg.model).eval(), cfg)
    return models


def _val_set(model: Any, cfg: Any) -> Any:
    from bevmtl.config import build

    dm = build(cfg.data)
    if model is not None:
        dm.request([task.data_request() for _, task in model.named_tasks()])
    return dm, dm.dataset("val")


def test_fig1_draws_every_task_through_its_drawing(task_models: dict[str, Any]) -> None:
    from bevmtl.cli.viz import _figure

    frames = "frames t, t-1, t-2 (T=3)"
    errors = "errors: TP green, FP red, FN blue"
    expected = {
        "motion": [frames, "ground truth", "prediction", errors],
        "detection": [frames],  # its drawing is boxes only
        "multitask": [frames, "motion: ground truth", "motion: prediction", f"motion: {errors}"],
    }
    for name, (model, cfg) in task_models.items():
        dm, ds = _val_set(model, cfg)
        panels, boxes = _figure(model, ds, ds[1], dm.grid)
        assert [title for title, _ in panels] == expected[name], name
        assert all(img.shape == (64, 64, 3) and img.dtype == np.uint8 for _, img in panels)
        assert "ground truth" in boxes, name  # the sequence's boxes/
        if name == "motion":
            assert set(boxes) == {"ground truth"}
        else:
            assert boxes["predicted"].shape == (3, 7), name
    # without a checkpoint: the frames and the sample's 0/1/255 label maps, and the boxes
    _, cfg = task_models["motion"]
    dm, ds = _val_set(None, cfg)
    panels, boxes = _figure(None, ds, ds[1], dm.grid)
    assert [title for title, _ in panels] == [frames, "labels: motion"]
    assert set(boxes) == {"ground truth"}


def test_outline_boxes_forward_up() -> None:
    from bevmtl.geometry import BEVGrid
    from bevmtl.pictures import BOX_COLOURS, outline_boxes

    grid = BEVGrid(x_range=(0, 0.6), y_range=(-0.2, 0.2), resolution=0.1)  # 6 x 4 cells
    image = np.zeros((6, 4, 3), np.uint8)
    box = np.array([[0.33, 0.03, 0.0, 0.4, 0.2, 0.2, 0.0]])  # x 0.13..0.53, y -0.07..0.13
    out = outline_boxes(image, {"predicted": box}, grid)
    drawn = (out == BOX_COLOURS["predicted"]).all(axis=2)
    ring = np.zeros((6, 4), bool)
    ring[0:5, 0:3] = True  # image rows: x 0.6 down; columns: y 0.2 down (forward up, +y left)
    ring[1:4, 1] = False
    np.testing.assert_array_equal(drawn, ring)
    assert not image.any()  # a copy
    assert outline_boxes(image, {"predicted": box[:0]}, grid) is image


def test_viz_and_gif_of_a_detection_only_checkpoint(
    task_models: dict[str, Any], tiny_root: Path, tmp_path: Path, compose_cfg: Any
) -> None:
    from PIL import Image

    from bevmtl.cli.train import build_system
    from bevmtl.cli.viz import render

    _, cfg = task_models["detection"]
    torch.manual_seed(0)
    _, module = build_system(cfg)
    ckpt = tmp_path / "detection.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, ckpt)
    viz = compose_cfg(
        "viz",
        [
            f"data.root={tiny_root}",
            *TINY_TRAIN[:6],
            f"ckpt_path={ckpt}",
            "windows=[1]",
            "animate=true",
            "max_animation_frames=2",
        ],
        tmp_path / "viz",
    )
    names = {p.name for p in render(viz)}
    assert names == {"fig1_01_000001.png", "fig3_01_000001.png", "sequence_01.gif"}
    with Image.open(tmp_path / "viz" / "sequence_01.gif") as gif:
        assert gif.n_frames == 2
        rgb = np.asarray(gif.convert("RGB"))
    yellow = (rgb[..., 0] > 200) & (rgb[..., 1] > 200) & (rgb[..., 2] < 80)
    assert yellow.any()  # the predicted boxes are outlined in the animation too


def _log_images(model: Any, cfg: Any, folder: Path) -> dict[str, Any]:
    """Run ``BEVImageLogger`` once for ``model`` on two validation windows; tag -> image."""
    from types import SimpleNamespace

    from pytorch_lightning.loggers import TensorBoardLogger
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from bevmtl.callbacks import BEVImageLogger

    dm, ds = _val_set(model, cfg)
    dm.datasets["val"] = ds
    logger = TensorBoardLogger(str(folder), name="", version="")
    trainer = SimpleNamespace(
        sanity_checking=False,
        is_global_zero=True,
        current_epoch=0,
        global_step=0,
        loggers=[logger],
        datamodule=dm,
    )
    module = SimpleNamespace(model=model, device=torch.device("cpu"))
    BEVImageLogger(num_windows=2).on_validation_epoch_end(trainer, module)  # type: ignore[arg-type]
    logger.experiment.flush()
    events = EventAccumulator(logger.log_dir, size_guidance={"images": 0})
    events.Reload()
    return {tag: events.Images(tag)[0] for tag in events.Tags()["images"]}


def test_callback_draws_detection_only_and_multitask_models(
    task_models: dict[str, Any], tmp_path: Path
) -> None:
    import io

    from PIL import Image

    windows = ("01_000000", "01_000005")
    for name, tasks in (("detection", ["detection"]), ("multitask", ["detection", "motion"])):
        model, cfg = task_models[name]
        images = _log_images(model, cfg, tmp_path / name)
        assert sorted(images) == [f"val/{t}/bev_{w}" for t in tasks for w in windows], name
        det = images[f"val/detection/bev_{windows[0]}"]
        assert det.height >= 256
        rgb = np.asarray(Image.open(io.BytesIO(det.encoded_image_string)).convert("RGB"))
        yellow = (rgb[..., 0] > 200) & (rgb[..., 1] > 200) & (rgb[..., 2] < 80)
        assert yellow.any(), name  # predicted boxes outlined
        if "motion" in tasks:  # frames | ground truth | prediction | errors
            motion = images[f"val/motion/bev_{windows[0]}"]
            assert motion.width > 3 * motion.height
