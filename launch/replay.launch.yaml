# The replay graph: the same nodes as launch/vehicle.launch.yaml, fed from a
# recorded drive (shared/spec/drive-format.md) and sending on a virtual CAN bus.
# `vehicle-nlos replay DRIVE.yaml` runs this file on the deterministic executor;
# `vehicle-nlos launch launch/replay.launch.yaml drive:=DRIVE.yaml` runs it live.
launch:
- arg: {name: drive, description: "the drive.yaml to replay"}
- arg: {name: can_log, default: "", description: "candump -L log of every frame sent (empty: none)"}
- arg: {name: can_interface, default: virtual, description: "python-can interface"}
- arg: {name: can_channel, default: vcan_replay, description: "python-can channel"}
- let: {name: params, value: "$(find-pkg-share vehicle_nlos)/launch/params"}

- node:
    pkg: vehicle_nlos
    exec: camera_ingest
    name: camera_ingest
    param:
    - {from: "$(var params)/camera_ingest.yaml"}
    - {name: drive, value: "$(var drive)"}
- node:
    pkg: vehicle_nlos
    exec: stabilizer
    name: stabilizer
    param:
    - {from: "$(var params)/stabilizer.yaml"}
    - {name: drive, value: "$(var drive)"}
    # replay: track frame k+1 (and map its ground pixels) in a child process while frame k goes
    # through the graph; the outputs are the same bytes
    - {name: tracker_process, value: true}
- node:
    pkg: vehicle_nlos
    exec: background
    name: background
    param:
    - {from: "$(var params)/background.yaml"}
- node:
    pkg: vehicle_nlos
    exec: corner_inference
    name: corner_inference
    param:
    - {from: "$(var params)/corner_inference.yaml"}
- node:
    pkg: vehicle_nlos
    exec: detector
    name: detector
    param:
    - {from: "$(var params)/detector.yaml"}
- node:
    pkg: vehicle_nlos
    exec: can_alert
    name: can_alert
    param:
    - {from: "$(var params)/can_alert.yaml"}
    - {name: interface, value: "$(var can_interface)"}
    - {name: channel, value: "$(var can_channel)"}
    - {name: can_log, value: "$(var can_log)"}
