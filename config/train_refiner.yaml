# any6d train refiner --config config/train_refiner.yaml
# Reproduces models/refiner.onnx: render shards (cached), train on CPU, export ONNX, write the card.
data:
  dir: .cache/refiner_data
  samples: 32000
  shard_size: 1000
  seed: 0
  workers: 2
synth:
  S: 64
  crop_scale: 1.4
  small_rot_deg: 10.0
  small_trans_frac: 0.06
  large_rot_deg: 35.0
  large_trans_frac: 0.25
  p_small: 0.5
  p_occluder: 0.6
  ycb_fraction: 0.5
  pool_size: 60
net:
  S: 64
  C: 6
  width: 32
  rot_max: 0.7
  trans_max: 0.7
  diff: true
train:
  epochs: 30
  batch: 32
  lr: 0.001
  weight_decay: 0.0001
  max_minutes: 35
  threads: 0
  val_fraction: 0.03
  seed: 0
  loss_beta: 0.2
  loss_scale: 10.0
out:
  model: models/refiner.onnx
  card: models/MODEL_CARD.md
