"""The simulated sensor rig: a spinning 64-beam LiDAR and the fixed KITTI camera calibration."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kitti import Calibration

#: ``(height, width)`` of the simulated camera image (KITTI's most common size).
IMAGE_SIZE = (375, 1242)

#: KITTI calibration of a typical frame (drive 2011_09_26): the matrices written to every ``calib`` file.
CALIB = {
    "P0": [7.070493e+02, 0.0, 6.040814e+02, 0.0, 0.0, 7.070493e+02, 1.805066e+02, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [7.070493e+02, 0.0, 6.040814e+02, -3.797842e+02, 0.0, 7.070493e+02, 1.805066e+02, 0.0,
           0.0, 0.0, 1.0, 0.0],
    "P2": [7.070493e+02, 0.0, 6.040814e+02, 4.575831e+01, 0.0, 7.070493e+02, 1.805066e+02, -3.454157e-01,
           0.0, 0.0, 1.0, 4.981016e-03],
    "P3": [7.070493e+02, 0.0, 6.040814e+02, -3.341081e+02, 0.0, 7.070493e+02, 1.805066e+02, 2.330660e+00,
           0.0, 0.0, 1.0, 3.201153e-03],
    "R0_rect": [9.999128e-01, 1.009263e-02, -8.511932e-03, -1.012729e-02, 9.999406e-01, -4.037671e-03,
                8.470675e-03, 4.123522e-03, 9.999556e-01],
    "Tr_velo_to_cam": [6.927964e-03, -9.999722e-01, -2.757829e-03, -2.457729e-02, -1.162982e-03,
                       2.749836e-03, -9.999955e-01, -6.127237e-02, 9.999753e-01, 6.931141e-03,
                       -1.143899e-03, -3.321029e-01],
    "Tr_imu_to_velo": [9.999976e-01, 7.553071e-04, -2.035826e-03, -8.086759e-01, -7.854027e-04,
                       9.998898e-01, -1.482298e-02, 3.195559e-01, 2.024406e-03, 1.482454e-02,
                       9.998881e-01, -7.997231e-01],
}

#: HDL-64E-like beam elevations (degrees), upper block then lower block.
HDL64_ELEVATIONS_DEG = tuple(np.round(np.concatenate([np.linspace(2.0, -8.33, 32),
                                                      np.linspace(-8.83, -24.8, 32)]), 4).tolist())


@dataclass(frozen=True)
class Sensor:
    """The simulated spinning LiDAR (defaults: a KITTI HDL-64E at 10 Hz)."""
    height: float = 1.73
    elevations_deg: tuple[float, ...] = HDL64_ELEVATIONS_DEG
    azimuth_resolution_deg: float = 0.17
    max_range: float = 120.0
    range_noise: float = 0.02
    dropout: float = 0.05
    far_dropout: float = 0.2
    reflectance_noise: float = 0.02

    @property
    def num_azimuths(self) -> int:
        return int(round(360.0 / self.azimuth_resolution_deg))


def default_calibration() -> Calibration:
    """The fixed KITTI calibration (:data:`CALIB`) used for every simulated frame."""
    extra = {k: CALIB[k] for k in ("P0", "P1", "P3", "Tr_imu_to_velo")}
    return Calibration.from_matrices(CALIB["P2"], CALIB["R0_rect"], CALIB["Tr_velo_to_cam"], extra=extra)
