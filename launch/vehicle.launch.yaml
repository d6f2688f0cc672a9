# The live graph on the vehicle: an OAK (DepthAI) or V4L2 camera, SocketCAN can0,
# on the threaded executor:
#   vehicle-nlos launch launch/vehicle.launch.yaml camera:=v4l2 device:=/dev/video0 calibration:=cal.yaml
# Calibration (the first frame's image_to_ground for this corner and mounting) is a
# parameter file written by `vehicle-nlos calibrate DRIVE.yaml ... --params FILE`.
launch:
- arg: {name: camera, default: depthai, description: "camera source: depthai | v4l2 (or video | images | bag, with camera_ingest.path:=FILE, for a desk test)"}
- arg: {name: device, default: "", description: "depthai MxID/serial or IP, or a V4L2 device path ('' = first)"}
- arg: {name: calibration, description: "parameter file setting stabilizer.image_to_ground (vehicle-nlos calibrate --params)"}
- arg: {name: can_interface, default: socketcan, description: "python-can interface"}
- arg: {name: can_channel, default: can0, description: "python-can channel"}
- arg: {name: namespace, default: "", description: "ROS namespace of the whole graph (one per corner camera)"}
- let: {name: params, value: "$(find-pkg-share vehicle_nlos)/launch/params"}

- group:
  - push_ros_namespace: {namespace: "$(var namespace)"}
  - node:
      pkg: vehicle_nlos
      exec: camera_ingest
      name: camera_ingest
      respawn: "true"
      param:
      - {from: "$(var params)/camera_ingest.yaml"}
      - {name: source, value: "$(var camera)"}
      - {name: device, value: "$(var device)"}
      - {name: wait_for_device, value: true}
  - node:
      pkg: vehicle_nlos
      exec: stabilizer
      name: stabilizer
      respawn: "true"
      param:
      - {from: "$(var params)/stabilizer.yaml"}
      - {from: "$(var calibration)"}
  - node:
      pkg: vehicle_nlos
      exec: background
      name: background
      respawn: "true"
      param:
      - {from: "$(var params)/background.yaml"}
  - node:
      pkg: vehicle_nlos
      exec: corner_inference
      name: corner_inference
      respawn: "true"
      param:
      - {from: "$(var params)/corner_inference.yaml"}
  - node:
      pkg: vehicle_nlos
      exec: detector
      name: detector
      respawn: "true"
      param:
      - {from: "$(var params)/detector.yaml"}
  - node:
      pkg: vehicle_nlos
      exec: can_alert
      name: can_alert
      respawn: "true"
      param:
      - {from: "$(var params)/can_alert.yaml"}
      - {name: interface, value: "$(var can_interface)"}
      - {name: channel, value: "$(var can_channel)"}
