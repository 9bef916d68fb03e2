# README's first command: `vrd demo --config configs/demo.yaml`.
# Generates Argoverse 2-format traffic (if missing), trains VRD and its open-loop-only control on 2 CPU cores,
# tests both and constant velocity on the same generated split, and draws dreamed rollouts.
data_root: data/demo_av2
num_scenarios: 1200
seed: 0
output_dir: runs/demo
torch_threads: 2
num_plots: 4
# Each variant trains for a fixed number of epochs (so the learning-rate schedule runs its course);
# the time limits are only a safety net on a slow machine.
train_minutes: 9.0
open_loop_train_minutes: 7.0
trainer:
  max_epochs: 30
  gradient_clip_val: 5.0
  num_sanity_val_steps: 0
  limit_val_batches: 0
  logger: false
data:
  batch_size: 16
  eval_batch_size: 32
  num_workers: 0
  horizon_s: 6.0
  include_lane_boundaries: false
  map_radius_m: 80.0
  # speed: train on the ego, the scored agents and the nearest others, at most 32 a scene (tests see all)
  max_train_agents: 32
model:
  hidden_dim: 64
  global_layers: 1
  history_stride: 2
  model_dt_s: 0.5
  sequence_length: 2
  horizon_s: 6.0
  learning_rate: 0.001
