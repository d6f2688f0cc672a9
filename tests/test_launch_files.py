"""The product's launch files load, name existing nodes and give every node valid parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vehicle_nlos.calibrate import param_file_text
from vehicle_nlos.replay import LAUNCH_FILE, project_share
from vehicle_nlos.runtime import DeterministicExecutor, build, load_launch

GRAPH = ["camera_ingest", "stabilizer", "background", "corner_inference", "detector", "can_alert"]


def test_replay_launch_builds_the_whole_graph() -> None:
    drive = project_share() / "sim_data/parked_approach/drive.yaml"
    specs = load_launch(project_share() / LAUNCH_FILE, {"drive": str(drive), "can_log": "/tmp/x.log"})
    assert [s.exec for s in specs] == GRAPH
    nodes = build(specs, DeterministicExecutor())  # constructing validates every parameter
    can = next(n for n in nodes if n.name == "can_alert")
    assert can.param("interface") == "virtual" and can.param("can_log") == "/tmp/x.log"


def test_vehicle_launch_uses_socketcan_and_the_calibration(tmp_path: Path) -> None:
    H = np.array([[0.01, 0.0, -3.0], [0.0, -0.02, 6.0], [0.0, 0.001, 1.0]])
    cal = tmp_path / "cal.yaml"
    cal.write_text(param_file_text(H))
    specs = load_launch(project_share() / "launch/vehicle.launch.yaml",
                        {"calibration": str(cal), "camera": "v4l2", "namespace": "front_left"})
    assert [s.exec for s in specs] == GRAPH
    assert all(s.namespace == "/front_left" and s.respawn for s in specs)
    nodes = build(specs, DeterministicExecutor())
    by_name = {n.name: n for n in nodes}
    assert by_name["can_alert"].param("interface") == "socketcan" and by_name["can_alert"].param("channel") == "can0"
    np.testing.assert_allclose(by_name["stabilizer"].param("image_to_ground"), H.ravel())
    assert by_name["camera_ingest"].param("source") == "v4l2"
    assert by_name["camera_ingest"].param("auto_exposure") is False


def test_print_refuses_what_the_start_would(capsys) -> None:
    """`launch --print` passed values each well-typed but unusable together, which the run then refused:
    it now runs every node's `check` (a drive loaded, nothing opened)."""
    from vehicle_nlos.cli import main

    launch = str(project_share() / LAUNCH_FILE)
    drive = f"drive:={project_share() / 'sim_data/parked_approach/drive.yaml'}"
    assert main(["launch", launch, drive, "--print"]) == 0
    capsys.readouterr()
    for override, words in (("detector.warmup_s:=0.5", "settling time"), ("camera_ingest.fourcc:=MJPEG", "fourcc"),
                            ("stabilizer.rho_min:=3.5", "rho_max 3.0"), ("can_log:=x.txt", ".log")):
        assert main(["launch", launch, drive, override, "--print"]) == 2, override
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and words in err, err
