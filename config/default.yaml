# The embedded default: replay a generated synthetic recording, register from its first frame,
# track, and publish over Zenoh in peer mode on loopback only (multicast scouting off).
# `any6d run --config config/default.yaml [flags]`; flags override these values.
source: "synthetic:demo"          # oak | oak:config/oak-d.yaml | replay:PATH | synthetic:SPEC
realtime: false                   # true: pace replay by stamps and drop stale frames like a camera
object: null                      # default: the shape's file name, or the recording's name for shape: depth
shape: null                       # mesh:PATH | cad:PATH | depth; `any6d demo` supplies a mesh: shape
mask: recording                   # PATH | recording (use the source's anchor mask); or set bbox / click
bbox: null                        # [x0, y0, x1, y1]
click: null                       # [x, y]
refiner_model: null               # default: the shipped models/refiner.onnx
threads: 0                        # 0 = all cores
max_frames: null
save_model: out/model
tracker:
  use_refiner: true              # recovery hypotheses and low-scoring frames (models/MODEL_CARD.md)
  refine_iters: 2
  use_colour: true                # photometric term in the ICP polish
  use_icp: true
  soft_conf: 0.25
  hard_conf: 0.15
  lost_frames: 3
  reacquire_conf: 0.75
register:
  use_refiner: false             # measured: it lowers anchor accuracy (models/MODEL_CARD.md)
  coarse_keep: 4
  size_samples: 12
sinks:
  pose_log: out/poses.jsonl
  bop_csv: null
  tum: null
  video: out/overlay.mp4
  zenoh: true
  zenoh_mode: null                # null: peer on loopback (or what zenoh_config sets)
  zenoh_port: 7447                # listens and connects on tcp/127.0.0.1 only
  ros2: false
