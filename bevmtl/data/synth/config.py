"""The generator's configuration (``SynthConfig``) and what a generated sequence reports
(``SynthSequenceInfo``)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

#: Largest share of a sequence's frames its quiet stretches may cover together: longer stretches
#: are shortened (with the default 15-frame stretch, in sequences under 30 frames), so that
#: traffic moves in the rest (``SynthConfig.quiet_frames``).
MAX_QUIET_SHARE = 0.5


@dataclass
class SynthConfig:
    """What the synthetic generator builds (plain types, so Hydra can instantiate it).

    Sensor:
        num_beams, num_azimuth: ray grid (rows x columns); 64 x 2350 gives about 120k points
            like KITTI's (whose ring estimate puts about 1.2 points in each filled cell of a
            64 x 2048 image).
        beam_layout: ``"hdl64e"`` (two blocks, denser at the top, like the real sensor) or
            ``"uniform"``.
        fov_up_deg, fov_down_deg: elevation of the top and bottom beams, degrees.
        scan_rate_hz: scans per second (10 Hz: objects move ``speed * 0.1 s`` per scan).
        min_range, max_range: returns outside [min, max] metres are dropped.
        range_noise: gaussian sigma of the measured range, metres.
        dropout: probability that a return is lost (grows to twice that at max range).
        sensor_height: LiDAR origin above the road, metres (the road is at z = -height).

    Scene:
        num_sequences, num_frames: sequences written by ``generate_dataset`` and scans in each.
        ego_speed: mean cruise speed of the ego car, m/s (it slows down for the turn).
        ego_stop_share: share of the sequences in which the ego car waits at a red light for the
            first 30-100 % of the scans, then pulls away: the world stands still in the sensor's
            frame, and only what truly moves changes. Off by default: with 0.2 the main job's
            model marked three times as many static points on real KITTI scans as moving.
        num_parked_cars, num_moving_cars, num_pedestrians, num_cyclists: objects per 100 frames
            (10 s of driving); shorter sequences get the full count, longer ones proportionally
            more. Objects that cannot be placed without collisions are left out.
        walking_fraction, moving_cyclist_fraction: share of pedestrians / cyclists that move.
        stop_probability: chance that a moving agent pauses once during the sequence.
        quiet_stretches, quiet_length: windows of ``quiet_length`` frames in which nothing moves;
            together at most half of the sequence (``quiet_frames`` says how long each is).
        box_range: objects within this horizontal distance of the sensor (metres) are listed in
            the boxes files, seen or not.
        seed: base seed of ``generate_dataset``; sequence k uses a seed derived from (seed, k).

    Realism (each can be switched off to measure what it does; the defaults are on):
        walk_speed_min, walk_speed_max: walking pedestrians' speed range, m/s (0.8-1.8: 8-18 cm
            per scan at 10 Hz); the others stand still (raw id 30 ``person``).
        cyclist_speed_min, cyclist_speed_max: riding cyclists' speed range, m/s.
        slow_car_fraction: share of the moving cars that manoeuvre at 0-3 m/s: start from a
            standstill, stop, or creep along the parking lane (parking).
        pose_noise_xyz, pose_noise_rot_deg: sigma of the per-scan error of the written poses
            (``poses.txt``) about the true ones, per axis, metres and degrees (SLAM-like); scans are
            cast from the true poses. Scan 0 keeps the identity.
        sweep_motion: cast each azimuth sector at its own time within the 1/scan_rate_hz sweep
            (ego and movers interpolated; the scan's time is the forward-looking column), so scans
            are skewed like raw (not deskewed) KITTI scans.
        terrain_slope: largest gradient of the terrain's planar slope (rise over run); the sensor
            stays level and follows the terrain's height.
        terrain_bumps: amplitude of the terrain's low-frequency bumps, metres (about; 3 waves of
            6-40 m wavelength).
        parking_bays: parking-lane stretches labelled ``parking`` (44) with bay markings.
        foliage_free_path: mean free path of a ray in tree crowns and bushes, metres: a ray
            returns from a random depth inside the foliage or passes through it (0: solid
            surfaces).
        thin_fences: fences of posts and rails instead of solid panels.
        facade_openings: windows and doors in building facades: recessed, or glass that
            returns nothing.
        ring_dropout_spread: log-normal sigma of the per-beam factor on ``dropout`` (some rings
            drop many more returns than others, fixed per sequence).
        weak_return_level: returns whose signal (albedo x (0.05 + 0.95 incidence cosine) / range^2,
            1 at 20 m head-on on a white surface) is low are lost with probability
            ``exp(-signal / level)``: dark, far and grazing surfaces (far road) thin out (0: off).
        remission_spread: log-normal sigma of the per-point remission about its material's.
        remission_incidence: share of the remission that follows the incidence cosine (the rest
            does not depend on the angle; KITTI's grazing road returns stay bright): remission =
            albedo x (1 - k + k cos) x range falloff x spread.
        remission_falloff: relative loss of remission from 0 m to ``max_range`` (linear).
        ego_car: rays that meet the ego car's own body return nothing (KITTI: the bottom rings
            are mostly empty). The body is a box ``ego_car_length`` x ``ego_car_width`` from
            0.25 m to ``ego_car_height`` above the road, its front ``ego_car_front`` metres ahead
            of the sensor, and an elliptic roof under the sensor, ``ego_roof_height`` above the
            road, ``ego_roof_half_length`` x ``ego_roof_half_width`` centred ``ego_roof_centre_x``
            (metres; KITTI's blind zone: about 3.7-4.5 m to the sides, 4.6 m ahead, 5-6 m behind).
        ego_shape_jitter: per sequence, the roof's half-axes, its centre and the body's front are
            scaled or moved by up to this share (uniform), so the blind zone's edge differs from
            car to car.
        roof_fixtures: at most this many fixtures on the roof per sequence (uniform 0..N; KITTI's
            cameras and GNSS antenna): boxes 0.05-0.2 m wide, 0.3-0.55 m from the sensor, their
            tops 0.12-0.25 m below it. Each casts a shadow that moves with the car: where a past
            scan saw no ground, the current one does, and that must not read as motion.
        verge_width: grass strip (terrain, 72) between the kerb and the sidewalk, metres (0: the
            sidewalk starts at the kerb).
        front_gardens: share of the buildings set back 3-9 m behind a hedge, with grass in front.
        street_trees: probability of a tree at each kerb-side furniture slot (every 7-16 m).
        verge_shrubs: share of the verge stretches between kerb-side trees and poles planted
            with low shrubs (0.6-1.3 m high; needs ``verge_width`` > 0.5 m).
        bike_lane_share: share of the streets with a bike lane (1.2-1.6 m between the traffic
            lane and the parking lane); the others put the parked cars and the kerb-side
            poles, trees and walls that much nearer the ego car (KITTI's residential streets).
            1 by default: with 0.5 the main job's model marked 3,050 static points per real
            scan as moving (``data/real_composite``) instead of about 400.
        car_clearance: gap (metres) every car keeps from the ego's keep-out box (10 x 2.2 m around
            the sensor) in every frame it exists; other agents keep 0.5 m. Cars parked beside the
            ego's lane or passing it closely are left out. (With 0.5 instead of 3.5 the main job
            scored 0.41 instead of 0.67 on the synthetic validation and marked 1,130 static
            points per real scan as moving instead of about 400.)
        parked_clearance: the same gap for cars that never move in the sequence (parked), or
            None: ``car_clearance``. A small value puts parked cars beside the ego's lane, as on
            KITTI's residential streets, while moving cars keep ``car_clearance``. (With 0.5 the
            main job, seeds 0 / 1, marked 399 / 408 static points per real scan as moving
            instead of 284 / 473, and the van 3.3 m beside the car drew no fewer of them.)
        hedge_share: probability that a gap between buildings is closed by a hedge (a row of
            overlapping bushes) instead of a few bushes.
    """

    num_sequences: int = 2
    num_frames: int = 100
    num_beams: int = 64
    num_azimuth: int = 2350
    beam_layout: str = "hdl64e"
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.9
    scan_rate_hz: float = 10.0
    min_range: float = 2.5
    max_range: float = 90.0
    range_noise: float = 0.02
    dropout: float = 0.03
    sensor_height: float = 1.73
    ego_speed: float = 9.0
    ego_stop_share: float = 0.0
    num_parked_cars: int = 6
    num_moving_cars: int = 6
    num_pedestrians: int = 14
    num_cyclists: int = 5
    walking_fraction: float = 0.6
    moving_cyclist_fraction: float = 0.7
    stop_probability: float = 0.25
    quiet_stretches: int = 1
    quiet_length: int = 15
    box_range: float = 100.0
    seed: int = 0
    walk_speed_min: float = 0.8
    walk_speed_max: float = 1.8
    cyclist_speed_min: float = 3.0
    cyclist_speed_max: float = 6.0
    slow_car_fraction: float = 0.3
    pose_noise_xyz: float = 0.02
    pose_noise_rot_deg: float = 0.05
    sweep_motion: bool = True
    terrain_slope: float = 0.03
    terrain_bumps: float = 0.03
    parking_bays: bool = True
    foliage_free_path: float = 0.8
    thin_fences: bool = True
    facade_openings: bool = True
    ring_dropout_spread: float = 0.6
    weak_return_level: float = 0.013
    remission_spread: float = 0.2
    remission_incidence: float = 0.2
    remission_falloff: float = 0.1
    ego_car: bool = True
    ego_car_length: float = 4.5
    ego_car_width: float = 1.8
    ego_car_height: float = 1.05
    ego_car_front: float = 1.5
    ego_roof_height: float = 1.45
    ego_roof_half_length: float = 0.85
    ego_roof_half_width: float = 0.65
    ego_roof_centre_x: float = -0.1
    ego_shape_jitter: float = 0.12
    roof_fixtures: int = 3
    verge_width: float = 1.2
    front_gardens: float = 0.85
    street_trees: float = 0.7
    hedge_share: float = 0.9
    verge_shrubs: float = 0.7
    car_clearance: float = 3.5
    parked_clearance: float | None = None
    bike_lane_share: float = 1.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose value is out of range."""
        ints = {
            "num_sequences": 1,
            "num_frames": 1,
            "num_beams": 2,
            "num_azimuth": 16,
            "num_parked_cars": 0,
            "num_moving_cars": 0,
            "num_pedestrians": 0,
            "num_cyclists": 0,
            "quiet_stretches": 0,
            "quiet_length": 0,
            "seed": 0,
            "roof_fixtures": 0,
        }
        for name, low in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"SynthConfig.{name} must be an integer, got {value!r}")
            if value < low:
                raise ValueError(f"SynthConfig.{name} must be >= {low}, got {value}")
        floats = {
            "fov_up_deg": (-90.0, 90.0),
            "fov_down_deg": (-90.0, 90.0),
            "scan_rate_hz": (1e-3, 1e3),
            "min_range": (0.0, 1e4),
            "max_range": (1e-3, 1e4),
            "range_noise": (0.0, 1.0),
            "dropout": (0.0, 0.999),
            "sensor_height": (0.5, 10.0),
            "ego_speed": (0.0, 40.0),
            "ego_stop_share": (0.0, 1.0),
            "bike_lane_share": (0.0, 1.0),
            "walking_fraction": (0.0, 1.0),
            "moving_cyclist_fraction": (0.0, 1.0),
            "stop_probability": (0.0, 1.0),
            "box_range": (1.0, 1e4),
            "walk_speed_min": (0.0, 5.0),
            "walk_speed_max": (0.0, 5.0),
            "cyclist_speed_min": (0.0, 15.0),
            "cyclist_speed_max": (0.0, 15.0),
            "slow_car_fraction": (0.0, 1.0),
            "pose_noise_xyz": (0.0, 1.0),
            "pose_noise_rot_deg": (0.0, 5.0),
            "terrain_slope": (0.0, 0.1),
            "terrain_bumps": (0.0, 0.5),
            "foliage_free_path": (0.0, 100.0),
            "ring_dropout_spread": (0.0, 3.0),
            "weak_return_level": (0.0, 1.0),
            "remission_spread": (0.0, 2.0),
            "remission_incidence": (0.0, 1.0),
            "remission_falloff": (0.0, 0.9),
            "ego_car_length": (0.0, 20.0),
            "ego_car_width": (0.0, 5.0),
            "ego_car_height": (0.0, 10.0),
            "ego_car_front": (0.0, 20.0),
            "ego_roof_height": (0.0, 10.0),
            "ego_roof_half_length": (0.0, 5.0),
            "ego_roof_half_width": (0.0, 5.0),
            "ego_roof_centre_x": (-5.0, 5.0),
            "ego_shape_jitter": (0.0, 0.5),
            "verge_width": (0.0, 3.0),
            "front_gardens": (0.0, 1.0),
            "street_trees": (0.0, 1.0),
            "hedge_share": (0.0, 1.0),
            "car_clearance": (0.0, 50.0),
            "parked_clearance": (0.0, 50.0),
            "verge_shrubs": (0.0, 1.0),
        }
        nullable = {"parked_clearance"}  # None: defer to another field
        for name, (lo, hi) in floats.items():
            value = getattr(self, name)
            if value is None and name in nullable:
                continue
            ok = isinstance(value, int | float | np.number) and not isinstance(value, bool)
            if not ok or not math.isfinite(float(value)) or not lo <= float(value) <= hi:
                kind = "null or a number" if name in nullable else "a number"
                raise ValueError(
                    f"SynthConfig.{name} must be {kind} in [{lo}, {hi}], got {value!r}"
                )
        if self.fov_down_deg >= self.fov_up_deg:
            raise ValueError(
                f"SynthConfig.fov_down_deg ({self.fov_down_deg}) must be below fov_up_deg "
                f"({self.fov_up_deg})"
            )
        if self.min_range >= self.max_range:
            raise ValueError(
                f"SynthConfig.min_range ({self.min_range}) must be below max_range "
                f"({self.max_range})"
            )
        for name in ("sweep_motion", "parking_bays", "thin_fences", "facade_openings", "ego_car"):
            value = getattr(self, name)
            if value not in (0, 1) or not isinstance(value, bool | int | np.integer):
                raise ValueError(f"SynthConfig.{name} must be a bool, got {value!r}")
            setattr(self, name, bool(value))  # 0/1 from a command line become bools
        if self.ego_car and max(self.ego_car_height, self.ego_roof_height) >= self.sensor_height:
            raise ValueError(
                "SynthConfig.ego_car_height and ego_roof_height must be below sensor_height "
                f"({self.sensor_height}) with ego_car"
            )
        for lo_name, hi_name in (
            ("walk_speed_min", "walk_speed_max"),
            ("cyclist_speed_min", "cyclist_speed_max"),
        ):
            if getattr(self, lo_name) > getattr(self, hi_name):
                raise ValueError(f"SynthConfig.{lo_name} must not exceed {hi_name}")
        if self.beam_layout not in ("hdl64e", "uniform"):
            raise ValueError(
                f"SynthConfig.beam_layout must be 'hdl64e' or 'uniform', got {self.beam_layout!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (JSON/YAML-safe)."""
        return dataclasses.asdict(self)

    @property
    def quiet_frames(self) -> int:
        """Frames per quiet stretch actually generated: ``quiet_length``, shortened so that the
        stretches cover at most ``MAX_QUIET_SHARE`` of the ``num_frames`` and leave at least one
        frame-to-frame step with motion (0: no stretch; a 2-frame sequence has none)."""
        if self.quiet_stretches == 0:
            return 0
        cap = min(int(self.num_frames * MAX_QUIET_SHARE), self.num_frames - 2)
        return min(self.quiet_length, max(cap, 0) // self.quiet_stretches)


def _field_value(name: str, text: str) -> Any:
    """``text`` as the type of ``SynthConfig.name``'s default (bool, int, float, else str; a
    field that defaults to None takes null/none or a number)."""
    fields = {f.name: f for f in dataclasses.fields(SynthConfig)}
    if name not in fields:
        raise ValueError(f"unknown SynthConfig field {name!r}; known: {', '.join(fields)}")
    default = fields[name].default
    if default is None:
        if text.strip().lower() in ("null", "none"):
            return None
        try:
            return float(text)
        except ValueError as err:
            raise ValueError(
                f"SynthConfig.{name}: expected null or a number, got {text!r}"
            ) from err
    if isinstance(default, bool):  # before int: bool is an int subclass
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"SynthConfig.{name}: expected true or false, got {text!r}")
    try:
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
    except ValueError as err:
        raise ValueError(f"SynthConfig.{name}: cannot convert {text!r} ({err})") from err
    return text


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["FIELD=VALUE", ...]`` (the command lines' ``--set``) as ``SynthConfig`` keyword
    arguments, each converted to its field's type; ``ValueError`` naming a bad item."""
    values: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set expects FIELD=VALUE, got {item!r}")
        values[name.strip()] = _field_value(name.strip(), text.strip())
    return values


@dataclass
class SynthSequenceInfo:
    """What ``generate_sequence`` wrote.

    Attributes:
        path: the sequence folder.
        seed: the seed it was generated from.
        poses: ``(F, 4, 4) float64`` LiDAR poses ``T_velo_i`` (scan i -> frame of scan 0), metres.
        num_points: ``(F,)`` points per scan; ``num_moving_points``: ``(F,)`` of them moving.
        quiet_windows: inclusive frame ranges ``(first, last)`` in which nothing moves.
        num_objects: things (instances) in the sequence.
        seconds: wall time spent generating and writing it.
        true_poses: ``(F, 4, 4) float64`` the poses the scans were cast from (``poses`` is what
            ``poses.txt`` holds: these with ``pose_noise_*`` applied), metres.
    """

    path: Path
    seed: int
    poses: F64
    num_points: I64
    num_moving_points: I64
    quiet_windows: list[tuple[int, int]]
    num_objects: int
    seconds: float
    true_poses: F64 = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 4)))

    @property
    def num_frames(self) -> int:
        return len(self.poses)
