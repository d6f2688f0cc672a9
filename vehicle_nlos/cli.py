"""The ``vehicle-nlos`` command line.

Subcommands live in the modules named in `SUBCOMMANDS` and are imported only
when used, so ``vehicle-nlos --help`` is fast and a machine without, say, a
DepthAI device still runs everything else. Each module provides
``add_arguments(parser)`` and ``run(args) -> int``. A `NlosError` (bad file,
bad parameter, missing device) is printed as one line, exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import os
import sys

# The matrices here are small (a 46x46 gain, 3x3 homographies): BLAS threads only
# contend with the node threads and with each other (measured: replay 3x slower on
# a loaded 2-core machine). Set before numpy is first imported; a user's setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from vehicle_nlos.errors import NlosError

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "launch": ("vehicle_nlos.runtime.launch_cmd", "run a ROS 2 YAML launch file"),
    "replay": ("vehicle_nlos.replay", "replay a recorded drive (drive.yaml) through the node graph"),
    "sim": ("vehicle_nlos.sim.cli", "render a simulated drive from a scenario file"),
    "listen": ("vehicle_nlos.can.listen", "decode NLOS alerts from a CAN bus or candump log"),
    "calibrate": ("vehicle_nlos.calibrate", "make a drive's image_to_ground homography"),
    "spacetime": ("vehicle_nlos.spacetime", "draw a space-time image of bearing profiles"),
}


def _available() -> dict[str, tuple[str, str]]:
    return {name: entry for name, entry in SUBCOMMANDS.items() if importlib.util.find_spec(entry[0]) is not None}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The parser; only the subcommand named in ``argv`` imports its module for its arguments."""
    parser = argparse.ArgumentParser(prog="vehicle-nlos",
                                     description="See pedestrians behind a building corner from the floor penumbra.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="logging level (default INFO)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = next((a for a in argv if a in SUBCOMMANDS), None)
    for name, (module, text) in _available().items():
        p = sub.add_parser(name, help=text, description=text)
        if name == chosen:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args, extra = parser.parse_known_args(argv)
    if extra:  # name:=value after an option (launch FILE --stats 5 a:=b) is still an assignment
        if getattr(args, "assignments", None) is None or not all(":=" in e for e in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.assignments += extra
    logging.basicConfig(level=args.log_level, format="[%(levelname)s] [%(name)s]: %(message)s")
    try:
        return int(args._run(args) or 0)
    except NlosError as exc:
        print(f"vehicle-nlos {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # output piped into `head`, which has gone: what it wanted was printed
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keeps the interpreter's final flush quiet
        return 0


if __name__ == "__main__":
    sys.exit(main())
