# any6d train refiner --config config/train_refiner_real.yaml [--resume]
# The refiner on the realistic simulator (tracker/sim/sensor.py; strengths drawn per pair): fine-tunes the
# shipped model on 240,000 distinct pairs, streamed 40 shards at a time so that each epoch sees new pairs
# (24 epochs = each pair 4 times, against 12 times 80,000 before), bounded by epochs so that a CPU run
# reproduces. Batch norm stays as folded into the shipped model (freeze_bn). Writes to out/ so that the
# shipped model is replaced only after `any6d bench refiner` says it is not worse on any case.
data:
  dir: .cache/refiner_data
  samples: 240000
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
  sim: real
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
  epochs: 24
  batch: 32
  lr: 0.0001
  weight_decay: 0.0001
  max_minutes: 600
  threads: 0
  val_fraction: 0.03
  seed: 0
  loss_beta: 1.0
  freeze_bn: true
  resident_shards: 40
init: models/refiner.onnx
out:
  model: out/refiner_real/refiner.onnx
  checkpoint: .cache/refiner_real.ckpt.pt   # torch state after every epoch: --resume continues from it
