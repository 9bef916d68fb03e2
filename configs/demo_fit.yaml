# The VRD that `vrd demo` trains, as a plain CLI config: `vrd fit --config configs/demo_fit.yaml` trains the same
# model on the same data (the demo generates data/demo_av2 first: `vrd generate av2 --out data/demo_av2
# --num-scenarios 1200 --seed 0`). Sized for 2 CPU cores. Its checkpoints describe themselves:
#   vrd test --ckpt_path runs/demo/vrd/checkpoints/last.ckpt --metrics_out m.json
seed_everything: 0
trainer:
  # 2,438 steps at batch 16 (46 epochs of the 840 generated training scenes).
  max_epochs: 46
  # A safety net on a slow machine; the epochs above let the one-cycle learning-rate schedule run its course. (9 min
  # was too tight: on a slower day of the same idle machine VRD reached 2,400 of its 2,438 steps in 9 min.)
  max_time: "00:00:15:00"
  gradient_clip_val: 5.0
  num_sanity_val_steps: 0
  limit_val_batches: 0
  logger: false
  default_root_dir: runs/demo/vrd
  callbacks:
    # The latest weights every epoch, as <default_root_dir>/checkpoints/last.ckpt: a killed run resumes with
    # --ckpt_path last. (Lightning writes last.ckpt only after a top-k save, so save_top_k must not be 0.)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "latest-{epoch}"
        save_top_k: 1
        save_last: true
        every_n_epochs: 1
model:
  class_path: vrd_lightning.module.VRD
  init_args:
    hidden_dim: 64
    global_layers: 1
    history_stride: 2
    model_dt_s: 0.5
    sequence_length: 2
    horizon_s: 6.0
    # The one-cycle peak: at a few thousand steps 2e-3 beat 1e-3 (minFDE1 6 s 5.92 against 6.01 at 40 epochs).
    learning_rate: 0.002
data:
  class_path: datamodules.av2_datamodule.Av2DataModule
  init_args:
    data_root: data/demo_av2
    batch_size: 16
    eval_batch_size: 32
    num_workers: 0
    horizon_s: 6.0
    include_lane_boundaries: false
    map_radius_m: 80.0
    # speed: train on the ego, the scored agents and the nearest others, at most 32 a scene (tests see all)
    max_train_agents: 32
    test_split: val
