"""Synthetic LiDAR sequences in the SemanticKITTI layout: bevmtl's built-in default dataset.

A 64-beam HDL-64E-like scanner rides on an ego car through a procedural street scene and every
ray is cast against the scene (first hit along the ray, so occlusion and shadows are real).

Scene (world frame: z up, road surface at z = 0, metres)
--------------------------------------------------------
* A main street along world x and a cross street along world y meet at one four-way junction.
  Each street has two driving lanes (right-hand traffic), bike lanes, parking lanes, raised
  sidewalks (kerb 10-16 cm) and terrain beyond; lane markings are brighter in remission.
* Buildings (boxes of random length, depth, height and setback, with gaps; many behind a front
  garden and a hedge), a grass verge with shrubs between kerb and sidewalk, fences and bushes in
  the gaps, trees (cylinder trunk + ellipsoid crown), street lamps (pole + arm) and traffic signs
  (pole + plate) along the sidewalks.
* Things (instance id > 0, consistent across frames): parked cars (10), moving cars (252) in both
  directions of both streets (oncoming and crossing traffic), pedestrians standing (30) or walking
  (254) along the sidewalks or across the road, cyclists standing (31) or riding (253) in the bike
  lanes. A car is a body box, a cabin box and four wheel boxes; a person two cylinders and a head
  ellipsoid; a cyclist two wheel plates, a frame, legs, a torso cylinder and a head.
* The ego drives in the right lane of the main street, brakes, turns left or right at the junction
  into the cross street and speeds up again; its pitch and roll are zero.
* "Quiet" stretches (``SynthConfig.quiet_stretches`` x ``quiet_length`` frames): every agent
  stands still, so those scans hold no moving point; agents may also pause on their own. The
  stretches together cover at most half of a sequence (``MAX_QUIET_SHARE``; a shorter sequence
  gets shorter stretches), so a short sequence is never quiet from end to end.

An object is *moving* in frame ``i`` when its world box differs between frames ``i - 1`` and
``i`` (frame 0 uses frames 0 and 1); moving objects advance by ``speed * 0.1 s`` per scan. Each
sweep is taken at one instant: the motion of the ego and of the objects during the 0.1 s sweep
(rolling shutter) is ignored.

Sensor (LiDAR frame: x forward, y left, z up, metres; mounted 1.73 m above the road)
-------------------------------------------------------------------------------------
Rays form an organised grid of ``num_beams`` beams x ``num_azimuth`` azimuth steps (by default
64 x 2350, which gives about 115k-125k points per scan). Beams cover +2.0 deg to -24.9 deg, by
default spaced like the real sensor (``beam_layout="hdl64e"``: an upper block of 32 beams about
1/3 deg apart and a lower block of 32 about 0.52 deg apart), or uniformly (``"uniform"``).
Column ``c`` looks at azimuth ``pi - (c + 0.5) * 2 pi / num_azimuth``. Ranges get gaussian noise
(``range_noise``, more on foliage), returns drop at random (``dropout``, more at long range), and
remission in [0, 1] follows material albedo, (weakly) incidence angle and range. Rays that meet
the ego car's own body and roof return nothing (``SynthConfig.ego_car``); returns closer than
``min_range`` are dropped.

Ray casting is vectorised numpy: each primitive is culled to the beam rows and the contiguous
(wrapping) azimuth interval it can subtend, only those rays are intersected (slab test for
yaw-oriented boxes, quadratic for vertical cylinders and ellipsoids, analytic planes for road,
sidewalk and kerb), and the nearest hit per ray is kept.

Output (``root/sequences/NN/``)
-------------------------------
``velodyne/NNNNNN.bin``, ``labels/NNNNNN.label``, ``poses.txt`` (camera-0 poses
``P_i = Tr . T_velo_i . Tr^-1`` with ``T_velo_i`` the LiDAR pose of scan i in the frame of scan 0),
``calib.txt`` (KITTI sequence 00's P0..P3 and Tr) and, as bevmtl's extension,
``boxes/NNNNNN.txt`` (see ``write_boxes``).

Modules: ``config`` (``SynthConfig``, ``SynthSequenceInfo``), ``sensor`` (beams, ray grid),
``raycast`` (primitives, intersection), ``scene`` (static street layout), ``agents`` (ego path,
movers, trajectories), ``render`` (one scan from a scene) and ``writer`` (SemanticKITTI files,
``generate_sequence``, ``generate_dataset``).

Output is deterministic per seed: the same seed and config give byte-identical files on the same
platform and numpy version.
"""

from bevmtl.data.boxes import BOX_CLASSES, Boxes, read_boxes, write_boxes
from bevmtl.data.synth.config import (
    MAX_QUIET_SHARE,
    SynthConfig,
    SynthSequenceInfo,
    parse_overrides,
)
from bevmtl.data.synth.sensor import beam_elevations
from bevmtl.data.synth.writer import (
    CONFIG_FILE,
    KITTI_P_SEQ00,
    generate_dataset,
    generate_sequence,
    recorded_config_differences,
    sequence_seed,
)

__all__ = [
    "BOX_CLASSES",
    "CONFIG_FILE",
    "KITTI_P_SEQ00",
    "MAX_QUIET_SHARE",
    "Boxes",
    "SynthConfig",
    "SynthSequenceInfo",
    "beam_elevations",
    "generate_dataset",
    "generate_sequence",
    "parse_overrides",
    "read_boxes",
    "recorded_config_differences",
    "sequence_seed",
    "write_boxes",
]
