"""A LiDAR street-scene simulator that writes KITTI-format object-detection frames.

Each frame is a procedurally generated street (road with lanes and markings, sidewalks,
buildings, fences, hedges, poles, trees, clutter) populated with **cars, vans, pedestrians and
cyclists** placed on the ground without overlapping each other, scanned by a spinning 64-beam
sensor modelled on the Velodyne HDL-64E of KITTI, by analytic ray casting in vectorised numpy.

Sensor model (:class:`Sensor`, all defaults KITTI-like):

* mounted ``1.73 m`` above the ground (the LiDAR frame's origin; the ground under it at
  ``z = -1.73``, level with the sensor);
* 64 beams, elevations ``+2.0 .. -8.33 deg`` (32 beams, ~1/3 deg apart) and ``-8.83 .. -24.8 deg``
  (32 beams, ~1/2 deg apart), as the HDL-64E's two laser blocks;
* full 360 deg sweep at ``0.17 deg`` azimuth resolution (2,118 rays per beam), a fixed per-beam
  azimuth offset (as the lasers' rotational calibration) and a random start phase per frame;
* maximum range 120 m, nearest hit per ray, gaussian range noise (sigma 2 cm), random dropout
  (5 %, plus up to 20 % more for dark surfaces at long range);
* reflectance in ``[0, 1]``: the surface's albedo times ``0.3 + 0.7 cos(incidence)`` plus noise
  (road ~0.15, lane markings ~0.7, car paint 0.05-0.65, glass, tyres, walls, foliage ...).
  Foliage and hedges are porous: part of the rays pass through them.

Point density therefore falls with distance exactly as on a real sensor (fewer rays reach a
farther object).

The ground is not flat (:class:`~.ground.Ground`): the road's camber, sidewalks rising towards the
frontage, a vertical curve along the road (crest or sag) and gentle undulations; over the area
0-60 m ahead and 30 m to either side it spans 1 m of height on average (slopes of up to 6 %).
Everything stands on it, each labelled object upright with its box's bottom on the ground under
its centre (the boxes' bottoms spread by 0.25 m, std, about ``z = -1.78``).

Objects are unions of primitives: cars and vans (body, cabin, four wheels), pedestrians (legs,
torso, arms, head), cyclists (wheels, frame, handlebar, rider); distractors are cuboids (walls,
fences, hedges, bins), vertical cylinders (poles, trunks) and spheres (tree canopies).  Primitive
surfaces lie 3 cm inside the labelled box so that range noise keeps the object's points in it.
Sizes spread as KITTI's (car l 3.9 +- 0.4, w 1.6 +- 0.1, h 1.5 +- 0.15 m; pedestrian 0.8 +- 0.2,
0.6 +- 0.1, 1.75 +- 0.1; cyclist 1.76 +- 0.2, 0.6 +- 0.1, 1.73 +- 0.1); headings are a few degrees
off the road's axis, with angled parking, cars pulling out, changing lanes and turning, and
pedestrians facing any way.

Labels (one :func:`pointenet.data.kitti_label.read_label`-style annotation per frame) cover the
objects in the camera's field of view, with a fixed KITTI calibration (:data:`CALIB`, the values of
a typical KITTI frame) and a 1242 x 375 image:

* the 2D box is the projection of the 3D box (:func:`pointenet.data.kitti.boxes_to_image_bbox`),
  clipped to the image; ``truncated`` is the fraction of the unclipped projected box outside it;
* ``occluded`` from the fraction ``f`` of the rays reaching the object's shape that were stopped by
  something nearer: 0 (``f < 0.15``), 1 (``f < 0.5``), 2 (otherwise), 3 (unknown: fewer than 10
  rays reach the object);
* an object with fewer than 5 LiDAR points (or none at all) becomes a ``DontCare`` region.

Every frame is a pure function of its seed (and of :data:`SIMULATOR_VERSION`, raised whenever the
frames a seed gives change: caches of frames key on it).  :func:`write_simulated_kitti` writes
``ROOT/training/{velodyne,label_2,calib,image_2}`` and ``ROOT/ImageSets/{train,val,trainval}.txt``;
frame ``i`` of ``write_simulated_kitti(root, n, seed)`` is ``simulate_frame((seed, i))``.

The package by role: :mod:`~.sensor` (the LiDAR and the camera calibration), :mod:`~.shapes`
(objects as primitives, class sizes), :mod:`~.street` (the street layout), :mod:`~.ground` (the
ground's height field and the rays' hits on it), :mod:`~.raycast`,
:mod:`~.labels` (KITTI annotations), :mod:`~.frame` (:func:`simulate_frame`), :mod:`~.writer`
(:func:`write_simulated_kitti`) and :mod:`~.png` (the image encoder).
"""

from .frame import simulate_frame
from .ground import Ground
from .labels import MIN_POINTS  # noqa: F401  (public, but an int: not in the API table)
from .png import blank_png
from .sensor import CALIB, HDL64_ELEVATIONS_DEG, IMAGE_SIZE, Sensor, default_calibration
from .shapes import LABEL_CLASSES
from .writer import write_simulated_kitti

#: Version of the frames a seed gives (public, but an int: not in the API table): 1, the first
#: simulator (flat ground, narrow size and heading spreads); 2, the ground's relief, KITTI-like size
#: and heading spreads, more pedestrians and cyclists.
SIMULATOR_VERSION = 2

__all__ = ["Sensor", "CALIB", "IMAGE_SIZE", "HDL64_ELEVATIONS_DEG", "default_calibration", "blank_png",
           "simulate_frame", "write_simulated_kitti", "LABEL_CLASSES", "Ground"]
