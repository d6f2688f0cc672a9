# camera_ingest: frames -> camera/image_raw (see nodes/camera_ingest.py and vehicle_nlos/camera/).
# In replay the launch file sets `drive`, whose video:/topic:/fps: then choose the source.
camera_ingest:
  ros__parameters:
    drive: ""                  # drive.yaml to replay ('' = use source/path below)
    source: auto               # auto (from path) | video | images | bag | depthai | v4l2
    path: ""                   # video file, image folder or bag; depthai: a video for ReplayVideo
    topic: ""                  # bags: sensor_msgs/Image or CompressedImage topic
    fps: 30.0                  # files: frame k at k/fps; cameras: requested rate
    start_s: 0.0               # files: publish from this drive time on
    duration_s: 0.0            # files: this many seconds of drive (0 = to the end)
    clock: fps                 # files: fps (k/fps, drive-format.md) | container (its own stamps)
    read_ahead: 4              # files: frames decoded ahead in a thread while the graph works (0 = off)
    encoding: mono8            # mono8 (luma: the Y plane of YUV video, limited range stretched to 0-255) | bgr8
    frame_id: camera
    depth_bits: 16             # image folders, bags' sensor_msgs/Image (not CompressedImage): data bits of
                               # 16-bit frames (12: a 12-bit camera's 0..4095)
    # live cameras
    device: ""                 # v4l2: /dev/videoN; depthai: MxID/serial or IP ('' = first USB device)
    width: 1280
    height: 720
    fourcc: MJPG               # v4l2 pixel format
    board_socket: CAM_A        # depthai: AUTO or CAM_A .. CAM_J
    # locked by default: auto exposure / white balance move the floor by far more than the 0.1% signal
    auto_exposure: false
    exposure_us: 10000         # 10 ms: a whole number of 100 Hz (50 Hz mains) flicker periods; 60 Hz mains: 8333
                               # (or 16667): street lights flicker at twice the mains frequency
    iso: 400                   # depthai sensitivity
    gain: -1.0                 # v4l2 gain (-1 = leave as the camera has it)
    auto_white_balance: false
    white_balance_k: 5000
    lens_position: -1          # focus: -1 = once at start, then held (v4l2: autofocus off); 0.. = that lens position
    stall_timeout_s: 0.5       # live: no frame this long -> invalid frames (downstream UNAVAILABLE)
    reconnect_min_s: 0.5       # lost camera: first retry after this, doubling ...
    reconnect_max_s: 8.0       # ... up to this
    wait_for_device: false     # true: start without a camera, publishing invalid frames until it appears
