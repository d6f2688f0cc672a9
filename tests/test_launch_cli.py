"""``vehicle-nlos launch`` as a subprocess: clean shutdown on SIGINT/SIGTERM, errors as one line.

The subprocess is ``tests/run_with_test_nodes.py``: the real command line with
the test nodes registered as package ``nlos_test`` (a launch file cannot name
Python code, so the test nodes have to be registered by the process itself).
"""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
RUNNER = [sys.executable, str(TESTS / "run_with_test_nodes.py")]
GRAPH = str(TESTS / "launch" / "live_graph.launch.yaml")


def _lines(stream, out: queue.Queue) -> None:
    for line in stream:
        out.put(line)
    out.put(None)


def _running_graph() -> tuple[subprocess.Popen, queue.Queue, list[str]]:
    """The test graph launched, once it runs and its rate monitor has reported: (process, stderr lines
    still to come, stderr lines so far)."""
    proc = subprocess.Popen([*RUNNER, "launch", GRAPH, "fps:=50", "--stats", "0.2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_lines, args=(proc.stderr, lines), daemon=True).start()
    seen: list[str] = []
    deadline = time.monotonic() + 30
    try:
        while not any("statistics:" in s for s in seen):
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            assert line is not None, "".join(seen)
            seen.append(line)
    except BaseException:
        proc.kill()
        raise
    return proc, lines, seen


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_launched_graph_stops_cleanly_on_signal(sig):
    """The graph's camera is endless: only the signal ends it. The bound is for a process that does not
    stop (it takes well under a second); a loaded machine may take seconds to tear an interpreter down."""
    proc, lines, seen = _running_graph()
    try:
        assert "running 3 nodes (threaded" in "".join(seen)
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = proc.wait(timeout=30)
        elapsed = time.monotonic() - t0
    finally:
        proc.kill()
    stdout = proc.stdout.read()
    while (line := lines.get(timeout=30)) is not None:
        seen.append(line)
    stderr = "".join(seen)
    assert rc == 0, stderr
    assert elapsed < 10.0, elapsed
    assert f"{sig.name}: shutting down" in stderr and "Traceback" not in stderr
    assert "/camera/image_raw" in stdout and "/reporter" in stdout  # final statistics table


def test_a_second_ctrl_c_while_stopping_does_not_abort_the_shutdown():
    """Ctrl-C twice in a row (a terminal's process group gets it as well): the old handlers came back
    before the shutdown ran, so the second aborted it (exit 130, a CAN log left empty)."""
    proc, lines, seen = _running_graph()
    try:
        for _ in range(3):
            proc.send_signal(signal.SIGINT)
            time.sleep(0.003)
        rc = proc.wait(timeout=30)
    finally:
        proc.kill()
    while (line := lines.get(timeout=30)) is not None:
        seen.append(line)
    stderr = "".join(seen)
    assert rc == 0 and "Traceback" not in stderr and "terminate called" not in stderr, stderr
    assert "/camera/image_raw" in proc.stdout.read()  # the final statistics: the shutdown ran to its end


def test_sigterm_while_the_nodes_start_stops_those_started(tmp_path):
    """SIGTERM while a node is still in on_start (a camera being opened): the process was killed outright,
    skipping on_stop of the nodes already started; now they are stopped (the one interrupted too: what it
    had acquired is released) and the exit status is 143."""
    marks = tmp_path / "marks"
    launch = tmp_path / "slow.launch.yaml"
    mark = f"{{name: marks, value: '{marks}'}}"
    launch.write_text("launch:\n"
                      f"- node: {{pkg: nlos_test, exec: slow_start, name: first, param: [{mark}]}}\n"
                      f"- node: {{pkg: nlos_test, exec: slow_start, name: slow, param: [{mark}, "
                      "{name: start_s, value: 30.0}]}\n")
    proc = subprocess.Popen([*RUNNER, "launch", str(launch)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 30
        while "/slow starting" not in (marks.read_text() if marks.exists() else ""):
            assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read()
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
    finally:
        proc.kill()
    assert rc == 128 + signal.SIGTERM, proc.stderr.read()
    assert marks.read_text().splitlines() == ["/first starting", "/first started", "/slow starting", "/slow stopped",
                                              "/first stopped"]


def test_print_nodes_with_overrides():
    out = subprocess.run([*RUNNER, "launch", GRAPH, "fps:=12", "camera.seed:=5", "--print"], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert "/camera  (nlos_test/fake_camera)" in out.stdout and "/reporter  (nlos_test/reporter, respawn)" in out.stdout
    # the values the nodes resolved (typed as declared), defaults included and marked
    assert "    fps: 12.0\n" in out.stdout and "    seed: 5\n" in out.stdout
    assert "    alpha: 0.2  (default)" in out.stdout and "    size: [24, 32]  (default)" in out.stdout


def test_print_validates_and_assignments_may_follow_options():
    """--print once printed an ill-typed parameter with status 0, and an assignment after an
    option (FILE --print a:=b) was 'unrecognized arguments'."""
    out = subprocess.run([*RUNNER, "launch", GRAPH, "--print", "fps:=12"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "fps: 12.0" in out.stdout, out.stderr
    out = subprocess.run([*RUNNER, "launch", GRAPH, "--print", "camera.fps:=fast"], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 2 and "bad value for parameter 'fps'" in out.stderr and not out.stdout
    out = subprocess.run([*RUNNER, "launch", GRAPH, "--print", "stray"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "unrecognized arguments: stray" in out.stderr


def test_show_args():
    out = subprocess.run([*RUNNER, "launch", GRAPH, "--show-args"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "'fps': camera frame rate (default: '30.0')" in out.stdout


def test_deterministic_run_to_the_end_of_the_stream(tmp_path):
    f = tmp_path / "d.launch.yaml"
    f.write_text("launch:\n- node: {pkg: nlos_test, exec: fake_camera, name: cam, param: [{name: frames, value: 20}]}\n"
                 "- node: {pkg: nlos_test, exec: smoother}\n")
    out = subprocess.run([*RUNNER, "launch", str(f), "--deterministic", "--stats", "1"], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    row = next(line for line in out.stdout.splitlines() if line.startswith("/ground/residual"))
    assert row.split()[1] == "20"


@pytest.mark.parametrize(("argv", "message"), [
    (["launch", "missing.launch.yaml"], "missing.launch.yaml: launch file not found"),
    (["launch", GRAPH, "fsp:=3"], "unknown launch argument 'fsp'"),
    (["launch", GRAPH, "camera.fps:=fast"], "key 'fps': node '/camera': bad value for parameter 'fps'"),
])
def test_errors_are_one_line_with_status_2(argv, message):
    out = subprocess.run([*RUNNER, *argv], capture_output=True, text=True, timeout=30)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and message in out.stderr and "Traceback" not in out.stderr
