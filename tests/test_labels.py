"""Raw SemanticKITTI ids <-> motion classes (bevmtl/data/labels.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bevmtl.data.labels import (
    IGNORE,
    MOVING,
    RAW_MOVING,
    RAW_STATIC,
    SEMANTIC,
    STATIC,
    MotionLabelMap,
    as_static,
)
from bevmtl.data.semantickitti import read_label, write_label, write_predictions

#: Raw ids of the official semantic-kitti-mos.yaml learning_map, by learning class.
MOS_UNLABELED = (0, 1)
MOS_STATIC = (9, 10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52, 60, 70, 71)
MOS_STATIC += (72, 80, 81, 99)
MOS_MOVING = (251, 252, 253, 254, 255, 256, 257, 258, 259)


def mos_yaml() -> str:
    """A learning-map file in the official semantic-kitti-mos.yaml layout (comments and all)."""
    lines = ['name: "kitti"', "labels:", '  0 : "unlabeled"', '  252: "moving-car"']
    lines.append("learning_map:")
    for ids, cls in ((MOS_UNLABELED, 0), (MOS_STATIC, 1), (MOS_MOVING, 2)):
        lines += [f"  {raw} : {cls}     # raw {raw}" for raw in ids]
    lines += [
        "learning_map_inv: # inverse of previous map",
        '  0: 0      # "unlabeled", and others ignored',
        '  1: 9      # "static"',
        '  2: 251    # "moving"',
        "learning_ignore: # Ignore classes",
        "  0: True",
        "  1: False",
        "  2: False",
        "split:",
        "  train: [0, 1, 2, 3, 4, 5, 6, 7, 9, 10]",
        "  valid: [8]",
    ]
    return "\n".join(lines) + "\n"


def write_yaml(tmp_path: Path, text: str, name: str = "semantic-kitti-mos.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ============================================================================ default table


def test_house_codes() -> None:
    assert (STATIC, MOVING, IGNORE) == (0, 1, 255)
    assert (RAW_STATIC, RAW_MOVING) == (9, 251)


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        (0, IGNORE),
        (1, IGNORE),
        (2, STATIC),
        (9, STATIC),
        (10, STATIC),
        (40, STATIC),
        (99, STATIC),
        (250, STATIC),
        (251, MOVING),
        (252, MOVING),
        (255, MOVING),
        (259, MOVING),
        (260, STATIC),
        (0xFFFF, STATIC),
    ],
)
def test_default_map_per_id(raw: int, expected: int) -> None:
    assert MotionLabelMap.default().motion(np.array([raw]))[0] == expected


def test_default_table_shape_and_counts() -> None:
    lm = MotionLabelMap.default()
    assert lm.table.shape == (1 << 16,)
    assert lm.table.dtype == np.uint8
    assert np.flatnonzero(lm.table == MOVING).tolist() == list(range(251, 260))
    assert np.flatnonzero(lm.table == IGNORE).tolist() == [0, 1]
    assert int((lm.table == STATIC).sum()) == (1 << 16) - 11
    assert (lm.raw_static, lm.raw_moving) == (9, 251)


def test_semantic_names_agree_with_default_map() -> None:
    motion = MotionLabelMap.default().motion(np.array(list(SEMANTIC.values())))
    for (name, raw), cls in zip(SEMANTIC.items(), motion, strict=True):
        if name in ("unlabeled", "outlier"):
            assert cls == IGNORE, name
        elif name.startswith("moving-"):
            assert cls == MOVING, name
        else:
            assert cls == STATIC, (name, raw)
    assert SEMANTIC["car"] == 10
    assert SEMANTIC["moving-car"] == 252


def test_motion_ignores_instance_bits_and_dtype() -> None:
    lm = MotionLabelMap.default()
    words = np.array([(7 << 16) | 252, (3 << 16) | 1, (1 << 16) | 40, 0xFFFF0000], dtype=np.uint32)
    out = lm.motion(words)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, [MOVING, IGNORE, STATIC, IGNORE])
    for dtype in (np.uint16, np.int32, np.int64):
        np.testing.assert_array_equal(
            lm.motion(np.array([0, 9, 253], dtype=dtype)), [IGNORE, STATIC, MOVING]
        )
    np.testing.assert_array_equal(lm.motion([251, 44]), [MOVING, STATIC])  # plain lists too
    assert lm.motion(np.zeros(0, dtype=np.uint16)).shape == (0,)


def test_motion_of_labels_read_from_disk(tmp_path: Path) -> None:
    path = tmp_path / "000000.label"
    write_label(path, [0, 1, 9, 40, 252, 259, 70], [0, 0, 0, 0, 4, 5, 0])
    sem, _ = read_label(path)
    np.testing.assert_array_equal(
        MotionLabelMap.default().motion(sem),
        [IGNORE, IGNORE, STATIC, STATIC, MOVING, MOVING, STATIC],
    )


def test_as_static_by_hand() -> None:
    # moving-car, -bicyclist, -person, -motorcyclist, -on-rails, -bus, -truck, -other-vehicle,
    # moving of no class, then ids that are static already (car, road, person, 9, 0)
    raw = np.array([252, 253, 254, 255, 256, 257, 258, 259, 251, 10, 40, 30, 9, 0], np.uint16)
    out = as_static(raw)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, [10, 31, 30, 32, 16, 13, 18, 20, 9, 10, 40, 30, 9, 0])
    table = MotionLabelMap.default()
    every = np.arange(1 << 16, dtype=np.uint16)
    assert not (table.motion(as_static(every)) == MOVING).any()
    changed = np.flatnonzero(as_static(every) != every)
    np.testing.assert_array_equal(changed, np.arange(251, 260))  # nothing else is touched


def test_to_raw() -> None:
    lm = MotionLabelMap.default()
    raw = lm.to_raw(np.array([True, False, True]))
    assert raw.dtype == np.uint32
    np.testing.assert_array_equal(raw, [251, 9, 251])
    np.testing.assert_array_equal(lm.to_raw([0, 1, 0, 0]), [9, 251, 9, 9])
    # Written predictions map back to the flags they came from.
    flags = np.array([0, 1, 1, 0, 1], dtype=bool)
    np.testing.assert_array_equal(lm.motion(lm.to_raw(flags)) == MOVING, flags)


# ============================================================================ from_yaml


def test_from_yaml_official_format_matches_default(tmp_path: Path) -> None:
    lm = MotionLabelMap.from_yaml(write_yaml(tmp_path, mos_yaml()))
    default = MotionLabelMap.default()
    listed = np.array(MOS_UNLABELED + MOS_STATIC + MOS_MOVING)
    np.testing.assert_array_equal(lm.table[listed], default.table[listed])
    np.testing.assert_array_equal(lm.motion(np.array(MOS_MOVING)), MOVING)
    np.testing.assert_array_equal(lm.motion(np.array(MOS_STATIC)), STATIC)
    np.testing.assert_array_equal(lm.motion(np.array(MOS_UNLABELED)), IGNORE)
    assert (lm.raw_static, lm.raw_moving) == (9, 251)
    # Ids the YAML does not list are ignored (as in the official tools), where the default
    # map calls them static.
    assert lm.motion(np.array([250]))[0] == IGNORE
    assert default.motion(np.array([250]))[0] == STATIC


def test_from_yaml_custom_raw_ids_round_trip_through_predictions(tmp_path: Path) -> None:
    text = (
        "learning_map: {0: 0, 40: 1, 50: 1, 252: 2, 253: 2}\n"
        "learning_map_inv: {0: 0, 1: 40, 2: 252}\n"
        "learning_ignore: {0: true, 1: false, 2: false}\n"
    )
    lm = MotionLabelMap.from_yaml(write_yaml(tmp_path, text, "custom.yaml"))
    assert (lm.raw_static, lm.raw_moving) == (40, 252)
    np.testing.assert_array_equal(
        lm.motion(np.array([0, 40, 50, 252, 253, 9])), [IGNORE, STATIC, STATIC, MOVING, MOVING, 255]
    )
    path = tmp_path / "pred.label"
    write_predictions(path, [True, False], label_map=lm)
    np.testing.assert_array_equal(np.fromfile(path, dtype=np.uint32), [252, 40])


def test_from_mapping_accepts_string_keys() -> None:
    doc = {
        "learning_map": {"0": "0", "9": "1", "251": "2"},
        "learning_map_inv": {"0": 0, "1": 9, "2": 251},
        "learning_ignore": {"0": True},
    }
    lm = MotionLabelMap.from_mapping(doc)
    np.testing.assert_array_equal(lm.motion(np.array([0, 9, 251])), [IGNORE, STATIC, MOVING])


MALFORMED = {
    "no_learning_map": (
        "learning_map_inv: {0: 0, 1: 9, 2: 251}\nlearning_ignore: {0: true}\n",
        "no 'learning_map'",
    ),
    "no_learning_map_inv": (
        "learning_map: {0: 0, 9: 1, 251: 2}\nlearning_ignore: {0: true}\n",
        "no 'learning_map_inv'",
    ),
    "learning_map_is_a_list": (
        "learning_map: [0, 1, 2]\nlearning_map_inv: {0: 0, 1: 9, 2: 251}\n",
        "no 'learning_map'",
    ),
    "two_moving_classes": (
        "learning_map: {0: 0, 9: 1, 251: 2, 252: 3}\n"
        "learning_map_inv: {0: 0, 1: 9, 2: 251, 3: 252}\n"
        "learning_ignore: {0: true}\n",
        "exactly one class with a raw id > 250",
    ),
    "no_moving_class": (
        "learning_map: {0: 0, 9: 1}\nlearning_map_inv: {0: 0, 1: 9}\nlearning_ignore: {0: true}\n",
        "found []",
    ),
    "no_ignore_so_two_static_classes": (
        "learning_map: {0: 0, 9: 1, 251: 2}\nlearning_map_inv: {0: 0, 1: 9, 2: 251}\n",
        "one static",
    ),
    "raw_id_beyond_16_bits": (
        "learning_map: {0: 0, 70000: 1, 251: 2}\n"
        "learning_map_inv: {0: 0, 1: 9, 2: 251}\nlearning_ignore: {0: true}\n",
        "70000 is not a 16-bit",
    ),
    "non_integer_raw_id": (
        "learning_map: {car: 1, 251: 2}\n"
        "learning_map_inv: {0: 0, 1: 9, 2: 251}\nlearning_ignore: {0: true}\n",
        "must be integers",
    ),
    "yaml_syntax_error": ("learning_map: {0: 0\nlearning_map_inv: [\n", "cannot read"),
    "top_level_list": ("- 1\n- 2\n", "no 'learning_map'"),
    "empty_file": ("", "no 'learning_map'"),
}


@pytest.mark.parametrize(("text", "fragment"), MALFORMED.values(), ids=MALFORMED.keys())
def test_from_yaml_malformed(tmp_path: Path, text: str, fragment: str) -> None:
    path = write_yaml(tmp_path, text)
    with pytest.raises(ValueError) as err:
        MotionLabelMap.from_yaml(path)
    msg = str(err.value)
    assert str(path) in msg
    assert fragment in msg, msg


def test_from_yaml_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    with pytest.raises(ValueError, match="cannot read learning map") as err:
        MotionLabelMap.from_yaml(path)
    assert str(path) in str(err.value)
