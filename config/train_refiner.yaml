# any6d train refiner --config config/train_refiner.yaml
# Reproduces models/refiner.onnx: render shards (cached), train on CPU, export ONNX, write the card.
# The shipped model was trained on the easy simulator (synth.sim: easy); config/train_refiner_real.yaml
# is the recipe on the realistic one.
data:
  dir: .cache/refiner_data
  samples: 80000
  shard_size: 1000
  seed: 0
  workers: 2
synth:
  S: 64
  crop_scale: 1.4
  small_rot_deg: 8.0
  small_trans_frac: 0.04
  large_rot_deg: 22.0
  large_trans_frac: 0.12
  p_small: 0.4
  p_occluder: 0.6
  ycb_fraction: 0.5
  pool_size: 60
  sim: easy
net:
  S: 64
  C: 6
  width: 32
  rot_max: 0.7
  trans_max: 0.7
  diff: true
  geo: true
  rot_unit: 0.1
  trans_unit: 0.05
train:
  epochs: 40
  batch: 32
  lr: 0.0003
  weight_decay: 0.0001
  max_minutes: 65
  threads: 0
  val_fraction: 0.03
  seed: 0
  loss_beta: 1.0
out:
  model: models/refiner.onnx
  card: models/MODEL_CARD.md
  checkpoint: .cache/refiner_train.ckpt.pt   # torch state after every epoch: --resume continues from it
