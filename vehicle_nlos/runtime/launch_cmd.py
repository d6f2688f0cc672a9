"""``vehicle-nlos launch FILE [name:=value ...] [node.param:=value ...]``: run a launch file.

Live (threaded executor) until Ctrl-C / SIGTERM, which stops every node
within a second and exits with status 0; ``--deterministic`` runs the graph
source-driven until the sources end instead (replay semantics).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import threading

from vehicle_nlos.errors import ConfigError
from vehicle_nlos.runtime.executor import DeterministicExecutor, Executor, ThreadedExecutor
from vehicle_nlos.runtime.launch import apply_overrides, build, declared_args, load_launch, parse_assignments

log = logging.getLogger("vehicle_nlos.launch")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="a ROS 2 YAML launch file (*.launch.yaml)")
    parser.add_argument("assignments", nargs="*", metavar="name:=value",
                        help="launch arguments; NODE.PARAM:=VALUE overrides a node parameter")
    parser.add_argument("--deterministic", action="store_true",
                        help="run source-driven and single-threaded until the sources end")
    parser.add_argument("--stats", type=float, metavar="SECONDS",
                        help="log per-topic rates and per-node processing times every SECONDS and at exit")
    parser.add_argument("--show-args", action="store_true", help="list the file's launch arguments and exit")
    parser.add_argument("--print", dest="print_nodes", action="store_true",
                        help="print the nodes with their parameters and exit")


def run(args: argparse.Namespace) -> int:
    if args.stats is not None and not (args.stats > 0 and math.isfinite(args.stats)):
        raise ConfigError(f"bad period {args.stats}", key="--stats", expected="seconds > 0")
    if args.show_args:
        for a in declared_args(args.file):
            default = "(required)" if a.default is None else f"(default: '{a.default}')"
            print(f"'{a.name}': {a.description} {default}")
        return 0
    launch_args, overrides = parse_assignments(args.assignments)
    specs = apply_overrides(load_launch(args.file, launch_args), overrides)
    if args.print_nodes:
        nodes = build(specs, DeterministicExecutor())  # validates every node's parameters (nothing starts)
        for node in nodes:
            node.check()  # the values together, as the start would (a drive loaded, no device opened)
        for s, node in zip(specs, nodes):
            print(f"{s.fqn}  ({s.pkg}/{s.exec}{', respawn' if s.respawn else ''})")
            for key, value in sorted(node.params.items()):  # as the node resolved them: defaults included
                default = "" if key in s.params else "  (default)"
                print(f"    {key}: {value!r}{default}")
            for src, dst in s.remaps:
                print(f"    remap {src} -> {dst}")
        return 0
    executor: Executor = DeterministicExecutor() if args.deterministic else ThreadedExecutor(
        stats_period_s=args.stats)
    build(specs, executor)
    mode = "deterministic" if args.deterministic else "threaded; Ctrl-C to stop"
    log.info("running %d nodes (%s): %s", len(specs), mode, ", ".join(s.fqn for s in specs))
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread and isinstance(executor, ThreadedExecutor):
        # what SIGINT does outside run()'s own handling: Ctrl-C as usual before it stops; once it is
        # stopping, a late Ctrl-C of the same burst (run() restores this handler) must not kill the exit
        def late_ctrl_c(signum: int, frame: object) -> None:
            if not executor.stopping:
                raise KeyboardInterrupt

        def early_sigterm(signum: int, frame: object) -> None:
            # SIGTERM while the nodes start (a device being opened) killed the process outright, skipping
            # the on_stop of the nodes already started; as SystemExit the start unwinds and stops them
            if not executor.stopping:
                raise SystemExit(128 + signum)

        signal.signal(signal.SIGINT, late_ctrl_c)
        signal.signal(signal.SIGTERM, early_sigterm)
    executor.run()
    if main_thread:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # to the exit: the interpreter's own would be SIG_DFL there
    if args.stats is not None:
        print(executor.report())
    log.info("stopped")
    return 0
