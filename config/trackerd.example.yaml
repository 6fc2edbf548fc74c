# trackerd daemon configuration (example for a 4-camera rig with one GPU).
# Every key, its default and its meaning: docs/configuration.md. Relative paths are relative to this
# file. Load check without starting anything:  trackerd run -c trackerd.yaml --check
#
# Unknown keys and bad values are rejected at start (exit status 78, which the systemd unit does not
# restart on), naming this file and the key.

sources:
  cameras:                       # one acquisition thread per camera; order = calibration order
    - {name: cam0, device: /dev/video0, width: 960, height: 540, fps: 30, fourcc: MJPG}
    - {name: cam1, device: /dev/video2, width: 960, height: 540, fps: 30, fourcc: MJPG}
    - {name: cam2, url: "rtsp://10.0.0.12/stream1"}
    - {name: cam3, url: "rtsp://10.0.0.13/stream1"}
  mode: timestamp                # live cameras: pair frames by capture time (the default for live)
  tolerance_ms: 16               # at most half a frame period apart (30 fps)
  stall_timeout_ms: 500          # a camera silent this long is reported (and left out of the solve)

calibration:
  path: /etc/trackerd/calibration.toml   # Pose2Sim/anipose TOML, OpenCV YAML, Qualisys .qca.txt, ...

body:
  preset: medium                 # a preset of trackerd/data/bodies/*.yaml, or "auto"
  height: 1.78                   # metres; null = the preset's; "auto" = estimated at initialisation

tracker:                         # the PSO (docs/configuration.md, "tracker")
  particles: 300                 # the budget on a CPU device, and with budget: fixed
  iterations: 10
  budget: auto                   # on a GPU: the largest budget whose frame time fits half the frame period
  seed: 0
  advanced:                      # the search's finer settings; the defaults are the measured ones
    init_slice: 2                # the automatic start spread over frames, 2 of its searches per frame

devices:
  use: [cuda:0]                  # one evaluation thread per device
  fallback_to_cpu: false         # no GPU -> exit with the reason (systemd restarts later)

processing:                      # image processing (docs/configuration.md, "processing")
  tracking_size: [480, 270]      # frames are resized to this before segmentation
  background: plate              # empty-scene plates made with `trackerd plate`
  threshold: 30
  workers: 4                     # processing threads (OpenCV releases the GIL)
  plates: /var/lib/trackerd/plates

ring_buffer:
  capacity: 4
  policy: live                   # latest frame set wins; overwritten sets are counted as drops

publisher:
  endpoint: tcp://127.0.0.1:5555 # loopback only unless allow_remote: true (then use curve keys)
  hwm: 100
  poses_jsonl: /var/lib/trackerd/poses.jsonl

timing:
  log: /var/lib/trackerd/timing.jsonl
  deadline_ms: 100               # end-to-end (capture -> published) budget per frame set

rerun:
  mode: web                      # rerun's web viewer and its relay, served by the daemon (docs/viewer.md)
  web_port: 9090                 # the page; bound to 127.0.0.1 (allow_remote: true for another bind)
  port: 9876                     # the relay the page streams from: a tunnel needs both ports. From a laptop:
  memory_limit: 512MiB           #   ssh -N -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 rig
                                 # then open the URL the daemon prints (http://127.0.0.1:9090/?url=...)

# record_input:                  # also record the raw input while tracking (replayable)
#   path: /var/lib/trackerd/recordings/session1
