"""The realism statistics (``bevmtl.data.realism``) and ``bevmtl-bench realism``.

Hand-computed overlaps, rings and range-image cells on constructed scans, the statistics of the
real scans in ``../shared/data`` (skipped without them), and the CLI end to end.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from conftest import MakeSequence

from bevmtl.cli import realism as cli
from bevmtl.data.realism import (
    NUM_AZIMUTH_BINS,
    NUM_RINGS,
    RealismError,
    Row,
    azimuth_bins,
    compare,
    dataset_statistics,
    empty_cells_per_ring,
    estimate_rings,
    format_table,
    hdl64e_elevations,
    histogram_overlap,
    pool,
    scan_statistics,
)
from bevmtl.data.semantickitti import DataError, write_scan
from bevmtl.errors import BEVMTLError

KITTI00_SCAN0_POINTS = 124668


def _points(elev_deg: npt.ArrayLike, az_rad: npt.ArrayLike, rng_m: npt.ArrayLike) -> np.ndarray:
    """``(N, 4) float32`` points (LiDAR frame, metres; remission 0.5) at elevation, azimuth and
    range."""
    el, az, r = np.broadcast_arrays(
        np.radians(np.asarray(elev_deg, float)), np.asarray(az_rad, float), np.asarray(rng_m, float)
    )
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    return np.column_stack([xyz, np.full(len(xyz), 0.5)]).astype(np.float32)


def _col_centre(col: npt.ArrayLike, num_bins: int = NUM_AZIMUTH_BINS) -> np.ndarray:
    """Azimuth [rad] of the centre of range-image column ``col``."""
    return np.pi - (np.asarray(col, float) + 0.5) * 2 * np.pi / num_bins


# ============================================================================ overlap


def test_histogram_overlap_hand_cases() -> None:
    assert histogram_overlap([1, 2, 3], [1, 2, 3]) == pytest.approx(1.0)
    assert histogram_overlap([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)  # normalised first
    assert histogram_overlap([1, 0, 0], [0, 0, 5]) == 0.0
    # [.25, .25, .5] vs [.5, .25, .25]: .25 + .25 + .25
    assert histogram_overlap([1, 1, 2], [2, 1, 1]) == pytest.approx(0.75)
    # [.1, .9] vs [.6, .4]: .1 + .4
    assert histogram_overlap([1, 9], [3, 2]) == pytest.approx(0.5)
    assert histogram_overlap([0, 0], [0, 0]) == 1.0
    assert histogram_overlap([0, 0], [0, 1]) == 0.0
    with pytest.raises(ValueError, match="same bins"):
        histogram_overlap([1, 2], [1, 2, 3])
    with pytest.raises(ValueError, match="non-negative"):
        histogram_overlap([1, -1], [1, 1])


# ============================================================================ rings, image


def test_hdl64e_elevations_layout() -> None:
    el = hdl64e_elevations()
    assert el.shape == (NUM_RINGS,)
    assert el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.9)
    upper, lower = np.diff(el[:32]), np.diff(el[32:])
    np.testing.assert_allclose(upper, -1 / 3, atol=1e-3)
    np.testing.assert_allclose(lower, -0.518, atol=2e-3)
    assert el[31] - el[32] == pytest.approx(0.5, abs=1e-3)


def test_estimate_rings_on_known_beams() -> None:
    """Points on each beam, jittered by less than half the beam spacing, at 3-70 m and every
    azimuth, get their beam's ring; points beyond the outer beams the outer rings."""
    rng = np.random.default_rng(0)
    beams = hdl64e_elevations()
    ring = np.repeat(np.arange(NUM_RINGS), 50)
    jitter = rng.uniform(-0.12, 0.12, ring.size)  # upper spacing 1/3 deg: cut at 1/6 deg
    pts = _points(
        beams[ring] + jitter, rng.uniform(-np.pi, np.pi, ring.size), rng.uniform(3, 70, ring.size)
    )
    np.testing.assert_array_equal(estimate_rings(pts), ring)
    outer = _points([5.0, -30.0], [0.0, 1.0], [10.0, 10.0])
    np.testing.assert_array_equal(estimate_rings(outer), [0, NUM_RINGS - 1])
    # a custom layout: 4 uniform beams at +1, -1, -3, -5 deg; cuts at 0, -2, -4
    custom = _points([0.5, -0.5, -2.5, -3.9, -4.1, -9.0], 0.0, 20.0)
    np.testing.assert_array_equal(estimate_rings(custom, [1, -1, -3, -5]), [0, 1, 2, 2, 3, 3])
    with pytest.raises(ValueError, match="descending"):
        estimate_rings(custom, [-1, 1])


def test_azimuth_bins_directions() -> None:
    # forward (+x), left (+y), right (-y), just left of straight back, just right of it
    az = np.array([0.0, np.pi / 2, -np.pi / 2, np.pi - 1e-4, -np.pi + 1e-4])
    pts = np.column_stack([np.cos(az), np.sin(az), np.zeros(5)])
    np.testing.assert_array_equal(azimuth_bins(pts), [1024, 512, 1536, 0, 2047])
    np.testing.assert_array_equal(azimuth_bins(pts, 8), [4, 2, 6, 0, 7])
    cols = np.arange(NUM_AZIMUTH_BINS)
    centres = np.column_stack([np.cos(_col_centre(cols)), np.sin(_col_centre(cols))])
    np.testing.assert_array_equal(azimuth_bins(centres), cols)


def test_empty_cells_per_ring_constructed_image() -> None:
    """A 4 x 8 image: ring 0 full, ring 1 every other cell, ring 2 one cell hit 3 times, ring 3
    empty."""
    rings = np.r_[np.zeros(8), np.ones(4), np.full(3, 2)].astype(int)
    cols = np.r_[np.arange(8), [0, 2, 4, 6], [5, 5, 5]]
    np.testing.assert_array_equal(empty_cells_per_ring(rings, cols, 4, 8), [0, 4, 7, 8])
    with pytest.raises(ValueError, match="image"):
        empty_cells_per_ring([4], [0], 4, 8)


def test_missing_returns_of_constructed_scan() -> None:
    """A scan with one return per (beam, column) cell except known holes: ring r misses r
    columns (its first r), so the empty share of ring r is r / 2048."""
    beams = hdl64e_elevations()
    ring, col = np.divmod(np.arange(NUM_RINGS * NUM_AZIMUTH_BINS), NUM_AZIMUTH_BINS)
    keep = col >= ring
    pts = _points(beams[ring[keep]], _col_centre(col[keep]), 15.0)
    stats = scan_statistics(pts)
    np.testing.assert_array_equal(stats.ring_empty, np.arange(NUM_RINGS))
    np.testing.assert_allclose(stats.empty_share, np.arange(NUM_RINGS) / NUM_AZIMUTH_BINS)
    np.testing.assert_array_equal(stats.ring_points, NUM_AZIMUTH_BINS - np.arange(NUM_RINGS))


# ============================================================================ statistics


def _labelled_scan() -> tuple[np.ndarray, np.ndarray]:
    """10 points: 4 road (40) at z -1.7, 2 vegetation (70), 1 building (50), 1 car (10) with an
    instance id in the upper bits, 1 pole (80, other), 1 unlabeled (0)."""
    sem = np.array([40, 40, 40, 40, 70, 70, 50, 10, 80, 0], dtype=np.uint32)
    sem[7] |= 3 << 16  # instance 3: only the low 16 bits are the class
    z = np.array([-1.7, -1.7, -1.7, -1.7, 0.5, 1.5, 2.5, -0.5, 0.0, -1.0])
    pts = np.column_stack([np.linspace(5, 50, 10), np.zeros(10), z, np.linspace(0, 0.9, 10)])
    return pts.astype(np.float32), sem


def test_scan_statistics_with_labels() -> None:
    pts, labels = _labelled_scan()
    s = scan_statistics(pts, labels)
    assert s.num_scans == 1 and s.num_points == 10 and s.labelled
    assert s.group_points == {
        "ground": 4,
        "vegetation": 2,
        "building": 1,
        "vehicle": 1,
        "other": 1,
        "unlabeled": 1,
    }
    shares = s.group_shares()
    assert shares is not None and shares["ground"] == pytest.approx(0.4)
    assert s.height_labels is not None
    assert s.height_labels.n == 5  # vegetation x2, building, car, pole (not road, not unlabeled)
    assert s.height_labels.mean == pytest.approx((0.5 + 1.5 + 2.5 - 0.5 + 0.0) / 5)
    assert s.height_rule.n == 6  # z > -1.4: everything but the road
    assert s.range.n == 10 and s.beyond_range == 0
    assert s.remission.mean == pytest.approx(pts[:, 3].astype(float).mean())
    assert s.remission_groups is not None and s.remission_groups["ground"].n == 4
    means = s.class_remission_mean()
    assert means is not None and means[10] == pytest.approx(pts[7, 3])


def test_near_range_counts_horizontal_range_within_10_m() -> None:
    # horizontal ranges 3.9, 4.1, 4.1, 9.99 m (counted) and 10.0, 30 m (not), at heights that
    # would change a 3-D range
    xy = np.array([[3.9, 0], [0, 4.1], [-4.1, 0], [0, -9.99], [10.0, 0], [30, 0]])
    z = np.array([-1.73, -1.73, 0.5, -1.0, -1.73, 0.0])
    pts = np.column_stack([xy, z, np.full(6, 0.3)]).astype(np.float32)
    s = scan_statistics(pts)
    h = s.near_range
    assert h.n == 4
    assert h.counts[15] == 1 and h.counts[16] == 2 and h.counts[39] == 1  # 0.25 m bins
    assert pool([s, s], "two").near_range.n == 8
    assert s.to_dict()["near_range_m"]["counts"][16] == 2
    row = next(r for r in compare(s, s) if r.statistic.startswith("near field"))
    assert row.score == pytest.approx(1.0) and row.passed
    assert row.synthetic == "4/scan, edge 4.00 m"  # 0.5 % of the points lie below 4.0 m


def test_scan_statistics_bad_input_names_the_scan() -> None:
    pts, labels = _labelled_scan()
    with pytest.raises(RealismError, match=r"scan7\.bin: 9 labels for 10 points"):
        scan_statistics(pts, labels[:9], name="scan7.bin")
    with pytest.raises(RealismError, match=r"scan7\.bin: empty scan"):
        scan_statistics(np.zeros((0, 4), np.float32), name="scan7.bin")
    with pytest.raises(RealismError, match=r"scan7\.bin: points must have shape"):
        scan_statistics(np.zeros((5, 3), np.float32), name="scan7.bin")
    with pytest.raises(RealismError, match=r"scan7\.bin: no finite points"):
        scan_statistics(np.full((2, 4), np.nan, np.float32), name="scan7.bin")
    assert issubclass(RealismError, BEVMTLError)
    bad = pts.copy()
    bad[0, 0] = np.nan
    s = scan_statistics(bad, labels)  # a non-finite row is left out with its label
    assert s.num_points == 9 and s.group_points is not None and s.group_points["ground"] == 3


def test_dataset_statistics_pools_scans(make_sequence: MakeSequence) -> None:
    seq = make_sequence(num_scans=3, num_points=200)
    s = dataset_statistics(seq.path)
    assert s.num_scans == 3 and s.points_per_scan.tolist() == [200, 200, 200]
    assert s.ring_points.sum() == 600 and s.range.n + s.beyond_range == 600
    assert s.labelled
    first = [scan_statistics(p, sem) for p, sem in zip(seq.points, seq.semantic, strict=True)]
    pooled = pool(first, "x")
    np.testing.assert_array_equal(pooled.ring_empty, s.ring_empty)
    np.testing.assert_array_equal(pooled.remission.counts, s.remission.counts)
    assert pooled.group_points == s.group_points
    assert dataset_statistics(seq.path, frames=2).num_scans == 2
    assert dataset_statistics(seq.path, frames=[2]).num_scans == 1
    with pytest.raises(RealismError, match="frames must be >= 1"):
        dataset_statistics(seq.path, frames=0)
    with pytest.raises(RealismError, match=r"not in 0\.\.2"):
        dataset_statistics(seq.path, frames=[5])


def test_dataset_statistics_bad_folders(tmp_path: Path, make_sequence: MakeSequence) -> None:
    with pytest.raises(DataError, match=re.escape(f"{tmp_path}: no 'velodyne' folder")):
        dataset_statistics(tmp_path)
    seq = make_sequence(num_scans=2, num_points=50)
    (seq.path / "velodyne" / "000001.bin").write_bytes(b"")
    with pytest.raises(BEVMTLError, match=r"000001\.bin: empty scan"):
        dataset_statistics(seq.path)
    write_scan(seq.path / "velodyne" / "000001.bin", np.zeros((49, 4), np.float32))
    with pytest.raises(BEVMTLError, match=r"000001\.label: holds 50 labels but its scan has 49"):
        dataset_statistics(seq.path)


def test_compare_identical_and_unlabelled(make_sequence: MakeSequence) -> None:
    labelled = dataset_statistics(make_sequence(num_scans=2, num_points=300).path)
    rows = compare(labelled, labelled)
    scored = [r for r in rows if r.score is not None]
    assert rows[0].statistic == "points per scan" and rows[0].score == 0.0 and rows[0].passed
    assert all(r.passed for r in scored)
    assert all(r.score == pytest.approx(1.0) for r in scored[1:])
    assert any("labels" in r.statistic for r in rows)  # height by labels where both have them
    unlabelled = dataset_statistics(
        make_sequence(name="01", num_scans=2, num_points=330, labels=False).path
    )
    rows = compare(labelled, unlabelled)
    assert rows[0].score == pytest.approx(300 / 330 - 1) and rows[0].passed  # within 10 %
    by_name = {r.statistic: r for r in rows}
    assert "height of non-ground points (z > -1.4 m)" in by_name
    assert by_name["remission, ground"].result == "n/a"
    assert by_name["share of points: ground"].real == "n/a"
    table = format_table(rows)
    lines = table.splitlines()
    assert len(lines) == len(rows) + 2
    assert lines[0].split("|")[1].strip() == "statistic"
    assert "-9.1%" in lines[2] and "PASS" in lines[2]


def test_format_table_pass_fail() -> None:
    rows = [
        Row("points per scan", "90", "100", -0.1 - 1e-9, "within 10%", False, relative=True),
        Row("range", "mean 1 m", "mean 2 m", 0.81234, ">= 0.80", True),
        Row("share", "1%", "n/a"),
    ]
    lines = format_table(rows).splitlines()
    assert "-10.0%" in lines[2] and "FAIL" in lines[2]
    assert "0.812" in lines[3] and "PASS" in lines[3]
    assert lines[4].count("|") == 7 and "PASS" not in lines[4]


# ============================================================================ real data


@pytest.fixture(scope="module")
def kitti00(shared_data: Path) -> Path:
    return shared_data / "kitti-odometry-seq00" / "sequences" / "00"


@pytest.fixture(scope="module")
def seq08(shared_data: Path) -> Path:
    return shared_data / "semantickitti-seq08-pair" / "sequences" / "08"


@pytest.mark.realdata
def test_real_kitti00_statistics(kitti00: Path) -> None:
    s = dataset_statistics(kitti00, frames=1)
    assert s.points_per_scan.tolist() == [KITTI00_SCAN0_POINTS]
    assert not s.labelled and s.group_shares() is None and s.height_labels is None
    assert s.ring_points.sum() == KITTI00_SCAN0_POINTS
    assert s.range.n + s.beyond_range == KITTI00_SCAN0_POINTS and s.beyond_range < 100
    assert 0.0 < s.empty_share.mean() < 0.5
    assert 0.2 < s.remission.mean < 0.4  # KITTI remission in [0, 0.99]
    assert -1.0 < s.height_rule.mean < 1.0


@pytest.mark.realdata
def test_real_seq08_statistics(seq08: Path) -> None:
    s = dataset_statistics(seq08)
    assert s.num_scans == 2 and s.labelled
    shares = s.group_shares()
    assert shares is not None and sum(shares.values()) == pytest.approx(1.0)
    assert 0.3 < shares["ground"] < 0.8 and shares["vegetation"] > 0.05
    assert s.height_labels is not None and s.height_labels.n > 10000


@pytest.mark.realdata
@pytest.mark.slow
def test_the_default_synthetic_sample_meets_every_goal(kitti00: Path, seq08: Path) -> None:
    """What the README claims of the generator: the report's default sample (``--sequences``
    and ``--frames`` defaults, ``SynthConfig`` defaults) passes every scored row against both
    shared real folders."""
    import tempfile

    from bevmtl.data.synth import generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        generate_dataset(tmp, cli.synth_config([], None))
        synthetic = pool(
            [dataset_statistics(p) for p in sorted((Path(tmp) / "sequences").iterdir())], "s"
        )
    for real in (kitti00, seq08):
        rows = compare(synthetic, dataset_statistics(real))
        scored = [r for r in rows if r.passed is not None]
        assert len(scored) >= 7, real
        assert all(r.passed for r in scored), [(r.statistic, r.score) for r in scored]


# ============================================================================ CLI


def test_cli_end_to_end_json_round_trip(
    make_sequence: MakeSequence, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    real = make_sequence(name="07", num_scans=2, num_points=400).path
    synthetic = make_sequence(name="00", num_scans=4, num_points=500, seed=1).path
    out = tmp_path / "out" / "realism.json"
    argv = ["--synthetic", str(synthetic), "--real", str(real), "--real", str(real)]
    assert cli.main([*argv, "--frames", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("| statistic") == 2 and "points per scan" in printed
    assert ("PASS" in printed or "FAIL" in printed) and f"wrote {out}" in printed
    doc = json.loads(out.read_text(encoding="utf-8"))
    expected = dataset_statistics(synthetic, 3)
    assert doc["synthetic"]["points_per_scan"] == expected.points_per_scan.tolist()
    assert doc["synthetic"]["ring_empty"] == expected.ring_empty.tolist()
    assert doc["synth_config"] is None
    assert len(doc["comparisons"]) == 2
    first = doc["comparisons"][0]
    assert first["real"]["points_per_scan"] == [400, 400]
    rows = compare(expected, dataset_statistics(real, 3))
    assert [r["statistic"] for r in first["rows"]] == [r.statistic for r in rows]
    assert [r["score"] for r in first["rows"]] == [r.score for r in rows]
    assert not [p.name for p in out.parent.iterdir() if p.name != "realism.json"]  # atomic


def test_cli_generates_synthetic(
    make_sequence: MakeSequence, capsys: pytest.CaptureFixture[str]
) -> None:
    real = make_sequence(num_scans=1, num_points=300).path
    argv = ["--real", str(real), "--frames", "2", "--set", "num_azimuth=300", "--sequences", "2"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "generated SynthConfig (num_azimuth=300; 2 sequences) (4 scans)" in out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--set", "no_such_field=1"], "unknown SynthConfig field"),
        (["--set", "num_azimuth"], "FIELD=VALUE"),
        (["--frames", "0"], "--frames must be >= 1"),
        (["--sequences", "0"], "--sequences must be >= 1"),
    ],
)
def test_cli_bad_arguments(
    make_sequence: MakeSequence, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    real = make_sequence(num_scans=1).path
    with pytest.raises(SystemExit) as exc:
        cli.main(["--real", str(real), *args])
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


def test_cli_bad_folder_one_line_exit_2(
    make_sequence: MakeSequence, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "no" / "such" / "sequence"
    synthetic = make_sequence().path
    with pytest.raises(SystemExit) as exc:
        cli.main(["--synthetic", str(synthetic), "--real", str(missing)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith("bevmtl-bench realism: error:") and str(missing) in err


def test_cli_without_real_data_says_pass_real(
    make_sequence: MakeSequence,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(cli, "default_real_dirs", lambda: [])
    with pytest.raises(SystemExit) as exc:
        cli.main(["--synthetic", str(make_sequence().path)])
    assert exc.value.code == 2
    assert "pass --real" in capsys.readouterr().err
