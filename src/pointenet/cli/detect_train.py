"""``pointenet detect train [--preset det-sim] [--data SPEC] [--out DIR] [key=value ...]``.

The arguments and the loop of ``pointenet train`` (checkpoints, resume, ``log.csv``,
``metrics.json``, progress bars, torchrun), for detection presets; the default is ``det-sim``
(the slim detector on simulated frames) and ``--data kitti:ROOT`` trains on a KITTI tree.
"""

from __future__ import annotations

from . import train

DEFAULT_PRESET = "det-sim"


def detection_presets() -> list[str]:
    """The shipped presets whose model is a detector."""
    from ..models.registry import list_presets, load_preset, model_task

    return [p for p in list_presets() if model_task(load_preset(p)["model"]["name"]) == "detection"]


def add_parser(sub) -> None:
    train.add_parser(sub)  # the same arguments as `pointenet train`
    p = sub.choices["train"]
    p.description = ("Train a detector with the loop of 'pointenet train' (checkpoints, resume, log.csv, "
                     "metrics.json, progress bars); default preset det-sim on simulated frames.")
    for action in p._actions:
        if action.dest == "preset":
            others = [p for p in detection_presets() if p != DEFAULT_PRESET]
            action.help = f"shipped detection preset (default: {DEFAULT_PRESET}; also {', '.join(others)})"
        elif action.dest == "data":
            action.help = "data set spec: simulated (default) or kitti:/path/to/kitti"
    for choice in getattr(sub, "_choices_actions", []):
        if choice.dest == "train":
            choice.help = "train a detector (default: det-sim, PointRCNN-style, on simulated frames)"
    p.set_defaults(run=run)


def run(args) -> int:
    from ..engine.config import load_config
    from ..models.registry import model_task

    if args.preset is None and args.config is None:
        args.preset = DEFAULT_PRESET
    name = load_config(args.preset, args.config, args.overrides)["model"]["name"]
    if model_task(name) != "detection":
        raise ValueError(f"'pointenet detect train' trains detectors; {args.preset or args.config} is a "
                         f"{name!r} config (use 'pointenet train')")
    return train.run(args)
