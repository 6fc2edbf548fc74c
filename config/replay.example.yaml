# Replay a recording through the daemon exactly as if it were live (same threads, queues, publisher).
# The recording folder (trackerd synth / trackerd record output) supplies the cameras, calibration
# and background plates. Relative paths are relative to this file: the recording below is the one
# `trackerd demo` writes, so from the repository root:
#   trackerd demo                                   # writes ./trackerd-demo/recording (and tracks it)
#   trackerd run -c config/replay.example.yaml --check
#   trackerd run -c config/replay.example.yaml
# Equivalent command line:
#   trackerd replay trackerd-demo/recording -c config/replay.example.yaml

recording: ../trackerd-demo/recording

sources:
  pacing: realtime               # release frames on their timestamps ("max": as fast as possible)
  speed: 1.0
  loop: false

body:
  preset: medium

tracker:
  particles: 64
  iterations: 5
  seed: 0

devices:
  use: [cpu]

processing:
  tracking_size: [240, 135]
  workers: auto

ring_buffer:
  capacity: 8
  policy: lossless               # every frame set is tracked, in order (the producer waits)

publisher:
  endpoint: tcp://127.0.0.1:5555
  poses_jsonl: out/poses.jsonl

timing:
  log: out/timing.jsonl
