"""SemanticCells: learning map, majority vote per cell, no labels, pickling, fingerprint."""

from __future__ import annotations

import pickle
from dataclasses import dataclass

import numpy as np
import pytest
from bevmtl.data.labels import SEMANTIC
from bevmtl.data.requests import SampleFields
from bevmtl.geometry import BEVGrid

from bev_semseg.fields import (
    DEFAULT_CLASSES,
    DEFAULT_LEARNING_MAP,
    FIELD_KEY,
    SemanticCells,
    resolve_learning_map,
)

ROAD, SIDEWALK, TERRAIN, BUILDING, VEGETATION, VEHICLE, PERSON = range(7)


@dataclass(frozen=True)
class _Frame:
    points: np.ndarray
    semantic: np.ndarray | None


@dataclass(frozen=True)
class _Window:
    frames: tuple[_Frame, ...]


def _window(semantic: list[int] | None, n: int | None = None) -> _Window:
    count = n if semantic is None else len(semantic)
    sem = None if semantic is None else np.asarray(semantic, dtype=np.uint16)
    return _Window((_Frame(np.zeros((count or 0, 4), dtype=np.float32), sem),))


#: a 2 x 3 grid (x 0..0.2 m, y 0..0.3 m at 0.1 m): cells 0..5, row-major (row = x)
GRID = BEVGrid(x_range=(0.0, 0.2), y_range=(0.0, 0.3), z_range=(-1.0, 1.0), resolution=0.1)


def test_is_a_sample_fields() -> None:
    cells = SemanticCells()
    assert isinstance(cells, SampleFields)
    assert cells.keys == (FIELD_KEY,) == ("bev_semseg",)
    assert cells.fill == {"bev_semseg": 255}


def test_majority_vote_by_hand() -> None:
    # point -> (raw id, cell):
    #   cell 0: road 40, road 40, sidewalk 48        -> road (2 votes to 1)
    #   cell 1: car 10, moving-car 252, person 30    -> vehicle (moving-car is a vehicle)
    #   cell 2: pole 80, pole 80, terrain 72         -> terrain (ignored points do not vote)
    #   cell 3: unlabeled 0, outlier 1               -> 255 (no labelled point)
    #   cell 4: building 50, vegetation 70           -> building (tie: lower class index)
    #   cell 5: no point                             -> 255
    #   outside (-1): person 30, person 30           -> not counted anywhere
    semantic = [40, 40, 48, 10, 252, 30, 80, 80, 72, 0, 1, 50, 70, 30, 30]
    cells = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 4, 4, -1, -1], dtype=np.int64)
    out = SemanticCells()(_window(semantic), cells, GRID)
    assert out is not None and set(out) == {"bev_semseg"}
    labels = out["bev_semseg"]
    assert labels.dtype == np.uint8 and labels.shape == (2, 3)
    assert labels.tolist() == [[ROAD, VEHICLE, TERRAIN], [255, BUILDING, 255]]


def test_vote_counts_by_hand_with_a_wider_grid() -> None:
    # H != W: 2 rows x 3 columns; cell (1, 2) = 5 gets 3 vegetation / 2 trunk (both vegetation)
    # and 4 building: vegetation 5 votes beat building 4.
    semantic = [70, 70, 70, 71, 71, 50, 50, 50, 50]
    cells = np.full(len(semantic), 5, dtype=np.int64)
    labels = SemanticCells()(_window(semantic), cells, GRID)["bev_semseg"]  # type: ignore[index]
    assert labels[1, 2] == VEGETATION
    assert (labels.reshape(-1)[:5] == 255).all()


def test_none_without_labels() -> None:
    cells = np.zeros(3, dtype=np.int64)
    assert SemanticCells()(_window(None, n=3), cells, GRID) is None


def test_no_point_gives_all_ignore() -> None:
    out = SemanticCells()(_window([]), np.zeros(0, dtype=np.int64), GRID)
    assert out is not None and (out["bev_semseg"] == 255).all()


def test_misaligned_cells_are_an_error() -> None:
    with pytest.raises(ValueError, match="aligned"):
        SemanticCells()(_window([40, 40]), np.zeros(3, dtype=np.int64), GRID)


def test_label_words_with_instance_bits() -> None:
    # a raw .label word: instance << 16 | semantic
    words = np.array([(7 << 16) | 10, 40], dtype=np.uint32)
    assert SemanticCells().point_classes(words).tolist() == [VEHICLE, ROAD]


def test_picklable_and_equal_after_pickling() -> None:
    cells = SemanticCells(("road", "vehicle"))
    back = pickle.loads(pickle.dumps(cells))
    assert back.classes == ("road", "vehicle")
    assert back.fingerprint() == cells.fingerprint()
    assert np.array_equal(back.table, cells.table)
    semantic, where = [10, 10, 40], np.array([0, 0, 1])
    a = cells(_window(semantic), where, GRID)
    b = back(_window(semantic), where, GRID)
    assert a is not None and b is not None
    assert np.array_equal(a["bev_semseg"], b["bev_semseg"])


def test_fingerprint_names_classes_map_and_ignore() -> None:
    base = SemanticCells().fingerprint()
    assert SemanticCells().fingerprint() == base
    assert SemanticCells(DEFAULT_CLASSES[:-1]).fingerprint() != base
    changed = {**DEFAULT_LEARNING_MAP, "road": (40,)}
    assert SemanticCells(learning_map=changed).fingerprint() != base
    assert SemanticCells(ignore_index=254).fingerprint() != base


def test_subset_of_classes_ignores_the_rest() -> None:
    cells = SemanticCells(("vehicle", "road"))  # order is the logit order
    assert cells.point_classes(np.array([10, 40, 48, 30], dtype=np.uint16)).tolist() == [
        0,
        1,
        255,
        255,
    ]


@pytest.mark.parametrize(
    ("classes", "learning_map", "match"),
    [
        ((), None, "empty"),
        (("road", "road"), None, "repeat"),
        (("road", "sky"), None, "no raw ids for class"),
        (("road",), {"road": []}, "lists no raw id"),
        (("road",), {"road": [70000]}, "16-bit"),
        (("road", "sidewalk"), {"road": [40], "sidewalk": [40]}, "both"),
    ],
)
def test_bad_maps_are_refused(classes, learning_map, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        resolve_learning_map(classes, learning_map)


def test_default_map_covers_the_synthetic_ids_and_moving_ids() -> None:
    table = SemanticCells().table
    # every id the synthetic generator writes, except thin poles and signs, has a class
    for name in ("road", "sidewalk", "terrain", "building", "fence", "vegetation", "trunk"):
        assert table[SEMANTIC[name]] != 255, name
    for name in ("car", "person", "bicyclist"):
        assert table[SEMANTIC[name]] != 255, name
    for name in ("pole", "traffic-sign", "unlabeled", "outlier"):
        assert table[SEMANTIC[name]] == 255, name
    # moving ids take their static class
    assert table[SEMANTIC["moving-car"]] == table[SEMANTIC["car"]] == VEHICLE
    assert table[SEMANTIC["moving-person"]] == table[SEMANTIC["person"]] == PERSON
    assert table[SEMANTIC["moving-bicyclist"]] == table[SEMANTIC["bicyclist"]] == PERSON
    for raw in range(252, 260):
        assert table[raw] != 255, raw


def test_on_the_data_module_samples(tiny_root, compose_train) -> None:
    """The task's request reaches bevmtl's data module: samples carry ``bev_semseg (H, W)``
    and batches ``has_bev_semseg``."""
    from bevmtl.config import build

    from bev_semseg.task import BEVSemSegTask
    from bev_semseg_testing import TINY_DATA

    cfg = compose_train([f"data.root={tiny_root}", *TINY_DATA])
    dm = build(cfg.data)
    task = BEVSemSegTask(head=lambda **kw: None)  # the head is not needed for the data
    dm.request([task.data_request()])
    dm.prepare_data()
    dm.setup("fit")
    sample = dm.dataset("val")[0]
    labels = sample["bev_semseg"]
    assert tuple(labels.shape) == dm.grid.shape == (64, 64)
    values = set(labels.unique().tolist())
    assert values <= {*range(7), 255} and len(values - {255}) >= 2
    batch = next(iter(dm.val_dataloader()))
    assert batch["bev_semseg"].shape == (2, 64, 64)
    assert batch["has_bev_semseg"].tolist() == [True, True]
    # every labelled cell holds at least one point of frame t
    occupied = np.zeros(64 * 64, dtype=bool)
    cells = sample["point_cells"].numpy()
    occupied[cells[cells >= 0]] = True
    assert not (labels.numpy().reshape(-1) != 255)[~occupied].any()


@pytest.mark.realdata
def test_real_semantickitti_frame() -> None:
    """On a real SemanticKITTI scan (sequence 08) every default class is found and most
    points have a class."""
    from bevmtl.data.semantickitti import read_label

    from bev_semseg_testing import SHARED_DATA

    path = SHARED_DATA / "semantickitti-seq08-pair" / "sequences" / "08" / "labels"
    if not path.is_dir():
        pytest.skip("../shared/data not present")
    semantic, _ = read_label(path / "000720.label")
    classes = SemanticCells().point_classes(semantic)
    found = set(np.unique(classes).tolist()) - {255}
    assert found == set(range(7))
    assert np.count_nonzero(classes != 255) / len(classes) > 0.9
