"""``vehicle-nlos sim``: render simulated drives from scenario files.

``vehicle-nlos sim SCENARIO.yaml OUTDIR`` renders one drive into OUTDIR;
``vehicle-nlos sim --all [ROOT]`` renders every ``ROOT/scenarios/*.yaml`` into
``ROOT/<name>/`` (ROOT defaults to ``sim_data``), which is how the committed
drives are regenerated: the same videos and people's truth byte for byte, the
homographies to the last bits of the floats (sim_data/README.md, "Regenerate").
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vehicle_nlos.errors import ConfigError
from vehicle_nlos.progress import ProgressBar
from vehicle_nlos.sim.scenario import load_scenario
from vehicle_nlos.sim.simulate import render_drive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", nargs="?", type=Path, help="scenario YAML file")
    parser.add_argument("outdir", nargs="?", type=Path, help="output folder (drive.yaml, video, truth.json)")
    parser.add_argument("--all", nargs="?", const=Path("sim_data"), type=Path, metavar="ROOT",
                        help="render every ROOT/scenarios/*.yaml into ROOT/<name>/ (default ROOT: sim_data)")
    parser.add_argument("--frames", type=int, default=None, help="render at most this many frames")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"bad frame count {args.frames}", key="--frames", expected="at least 1")
    if args.all is not None:
        if args.scenario or args.outdir:
            raise ConfigError("give either SCENARIO.yaml OUTDIR or --all [ROOT], not both")
        files = sorted((args.all / "scenarios").glob("*.yaml"))
        if not files:
            raise ConfigError("no scenario files", file=args.all / "scenarios", expected="*.yaml")
        jobs = [(load_scenario(f), None) for f in files]
        jobs = [(sc, args.all / sc.name) for sc, _ in jobs]
    else:
        if args.scenario is None or args.outdir is None:
            raise ConfigError("need SCENARIO.yaml and OUTDIR (or --all [ROOT])")
        jobs = [(load_scenario(args.scenario), args.outdir)]
    for sc, outdir in jobs:
        try:
            Path(outdir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file there, or a folder that cannot be written
            raise ConfigError(f"cannot make the output folder: {exc.strerror or exc}", file=outdir,
                              key="OUTDIR", expected="a folder that can be written") from None
        bar = None if args.quiet else ProgressBar(f"{sc.name:<24}")
        path = render_drive(sc, outdir, progress=bar, max_frames=args.frames)
        if bar is None:
            print(path)
        else:
            bar.close()
    return 0
