"""Regenerate tests/fixtures/kitti_devkit/*.json: the official KITTI devkit's AP on the test sets.

The sets are those of ``tests/test_kitti_eval.py`` (``DEVKIT_SETS``, seeded generators, plus the
six real frames of ``../shared/data/kitti``).  For each set this script writes the ground truth
and the detections as KITTI files, exactly as the test does, runs the devkit's
``evaluate_object`` on them, reads its 41-point precision curves (printed at 17 digits) and
stores AP R40 (points 1..40, / 40) and R11 (points 0, 4, ..., 40, / 11) in percent, for the
three classes x bbox / bev / 3d x easy / moderate / hard, with a hash of the input files.

The devkit is not part of this repository.  Given its source (``cpp/evaluate_object.cpp`` and
``mail.h`` of the KITTI object development kit) ``--source`` applies the changes listed in
:data:`PATCHES` (file paths and frame count from the command line, precision curves at 17
digits, no gnuplot / mail) to a copy and compiles it with g++ (boost headers needed)::

    python scripts/kitti_devkit_figures.py --source /path/to/devkit/cpp --work /tmp/devkit
    python scripts/kitti_devkit_figures.py --devkit /tmp/devkit/evaluate_object --work /tmp/devkit

The patched binary runs as ``evaluate_object RESULT_DIR GT_DIR N_FRAMES`` (detections in
``RESULT_DIR/data/``, frames ``000000 .. N_FRAMES-1``; statistics written to ``RESULT_DIR``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "fixtures" / "kitti_devkit"
CLASSES = ("car", "pedestrian", "cyclist")
LEVELS = ("easy", "moderate", "hard")
#: devkit statistics file suffix for each of our metric names
STATS = {"bbox": "detection", "bev": "detection_ground", "3d": "detection_3d"}

#: (original text, replacement) applied once each to evaluate_object.cpp
PATCHES: Tuple[Tuple[str, str], ...] = (
    ("const int32_t N_TESTIMAGES = 7518;", "int32_t N_TESTIMAGES = 7518;\nstring GT_DIR;"),
    ('fprintf(fp_det, "%f ", precision[i]);', 'fprintf(fp_det, "%.17g ", precision[i]);'),
    ('fprintf(fp_ori, "%f ", aos[i]);', 'fprintf(fp_ori, "%.17g ", aos[i]);'),
    ("  fclose(fp);\n\n  // create png + eps", "  fclose(fp);\n  return;\n\n  // create png + eps"),
    ('string gt_dir = "data/object/label_2";', "string gt_dir = GT_DIR;"),
    ('string result_dir = "results/" + result_sha;', "string result_dir = result_sha;"),
    ("string result_sha = argv[1];",
     "string result_sha = argv[1];\n  if (argc == 4) { GT_DIR = argv[2]; N_TESTIMAGES = atoi(argv[3]); }"),
    ("mail = new Mail(argv[3]);", "mail = new Mail();"),
    ('system(("rm -r results/" + result_sha).c_str());', "return 1;"),
)


def build_devkit(source: Path, work: Path) -> Path:
    """Patch ``source/evaluate_object.cpp`` into ``work`` and compile it; returns the binary."""
    text = (source / "evaluate_object.cpp").read_text()
    for old, new in PATCHES:
        if text.count(old) != 1:
            raise SystemExit(f"evaluate_object.cpp: expected {old!r} exactly once, found {text.count(old)}")
        text = text.replace(old, new)
    work.mkdir(parents=True, exist_ok=True)
    (work / "evaluate_object.cpp").write_text(text)
    shutil.copy(source / "mail.h", work / "mail.h")
    binary = work / "evaluate_object"
    cmd = ["g++", "-O2", "-std=c++14", "-w", "-o", str(binary), str(work / "evaluate_object.cpp")]
    print(" ".join(cmd))
    subprocess.run(cmd, check=True)
    return binary


def load_sets():
    """The test module's set generators (imported from tests/, so both use one definition)."""
    sys.path.insert(0, str(ROOT / "tests"))
    import test_kitti_eval as t  # noqa: E402

    return t


def run_devkit(binary: Path, label_dir: Path, result_dir: Path, n_frames: int) -> Dict:
    """AP R40 / R11 (percent) from the devkit's precision curves: ``{cls: {metric_rXX: {level: AP}}}``."""
    proc = subprocess.run([str(binary), str(result_dir), str(label_dir), str(n_frames)], capture_output=True,
                          text=True, cwd=result_dir)
    if proc.returncode != 0 or "ERROR" in proc.stdout:
        raise SystemExit(f"devkit failed on {result_dir}:\n{proc.stdout}\n{proc.stderr}")
    out: Dict = {}
    for cls in CLASSES:
        for metric, suffix in STATS.items():
            path = result_dir / f"stats_{cls}_{suffix}.txt"
            if not path.is_file():  # the devkit skips a class nobody detected
                continue
            curves = [[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()]
            assert len(curves) == 3 and all(len(c) == 41 for c in curves), path
            r40 = {lv: 100 * sum(c[1:]) / 40 for lv, c in zip(LEVELS, curves)}
            r11 = {lv: 100 * sum(c[0::4]) / 11 for lv, c in zip(LEVELS, curves)}
            out.setdefault(cls, {})[f"{metric}_r40"] = r40
            out[cls][f"{metric}_r11"] = r11
    return out


def write_inputs(t, folder: Path, gt: Sequence, dt: Sequence) -> Tuple[Path, Path]:
    """The set's KITTI files, as the test writes them; returns (label dir, result dir)."""
    label_dir, result_dir = folder / "label_2", folder / "result"
    if folder.exists():
        shutil.rmtree(folder)
    t.write_kitti_files(label_dir, result_dir / "data", gt, dt)
    return label_dir, result_dir


def figures_for(t, binary: Path, name: str, work: Path) -> Dict:
    gt, dt = t.devkit_set(name)
    label_dir, result_dir = write_inputs(t, work / name, gt, dt)
    return {"set": name, "frames": len(gt), "inputs_sha256": t.inputs_sha256(label_dir, result_dir / "data"),
            "devkit": "cpp/evaluate_object.cpp, KITTI object devkit (sunnyln/kitti-devkit 83cde86), PATCHES of "
                      "scripts/kitti_devkit_figures.py",
            "ap": run_devkit(binary, label_dir, result_dir, len(gt))}


def main(argv: List[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--source", type=Path, help="folder with the devkit's evaluate_object.cpp and mail.h")
    g.add_argument("--devkit", type=Path, help="an evaluate_object already built by --source")
    p.add_argument("--work", type=Path, required=True, help="scratch folder (outside the repository)")
    p.add_argument("--sets", nargs="*", default=None, help="set names (default: all of DEVKIT_SETS)")
    p.add_argument("--out", type=Path, default=FIXTURES)
    args = p.parse_args(argv)
    binary = build_devkit(args.source, args.work / "build") if args.source else args.devkit.resolve()
    t = load_sets()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.sets or list(t.DEVKIT_SETS):
        fig = figures_for(t, binary, name, args.work.resolve() / "sets")
        (args.out / f"{name}.json").write_text(json.dumps(fig, indent=1) + "\n")
        n = sum(len(v) for c in fig["ap"].values() for v in c.values())
        print(f"{name}: {fig['frames']} frames, {n} figures -> {args.out / (name + '.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
