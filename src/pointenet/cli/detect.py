"""``pointenet detect ACTION``: scene-level 3D object detection on KITTI-format data.

Each action lives in its own module ``detect_<action>.py`` exposing ``add_parser(sub)``;
this file only groups them under one sub-command.
"""

from __future__ import annotations

import importlib

ACTIONS = ("eval", "simulate", "train", "predict")


def add_parser(sub) -> None:
    p = sub.add_parser("detect", help="3D object detection on KITTI-format LiDAR data")
    actions = p.add_subparsers(dest="action", required=True)
    for name in ACTIONS:
        try:
            module = importlib.import_module(f"{__package__}.detect_{name}")
        except ModuleNotFoundError as err:
            if err.name != f"{__package__}.detect_{name}":
                raise
            continue  # action not built yet
        module.add_parser(actions)
