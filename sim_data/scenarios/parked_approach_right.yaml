description: parked_approach's mirror image, a corner on the right of the road (drive.yaml's homography holds the reflection); one person (dark clothing) walks toward the corner at 1.4 m/s from 9.9 m and emerges at ~6.3 s
expect: approach
seed: 101
side: right
duration_s: 10.0
vehicle: {x: 2.5, y0: -5.0, speed: [[0, 0.0]]}
people:
  - {path: [[0, -9.8, 1.3], [10, 4.2, 1.3]], radiance: 0.08}
codec: {name: h264, crf: 18}
