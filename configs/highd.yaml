# VRD on highD (highways; data_root/data, lanes from the lane markings).
# The recordings are resampled to 10 Hz and cut into 11 s windows (4 s observed, then the horizon), in time blocks
# that never share a frame across splits. Frame rate, origin and location come from each recording's files.
#   vrd fit  --config configs/highd.yaml --data.data_root /path/to/highd
#   vrd test --config configs/highd.yaml --data.data_root /path/to/highd --ckpt_path last --metrics_out m.json
#   vrd test --config configs/highd.yaml --data.data_root /path/to/highd --model=ConstantVelocity --metrics_out cv.json
seed_everything: 0
trainer:
  max_epochs: 70  # the paper's main runs
  accelerator: auto
  devices: auto
  gradient_clip_val: 5.0
  default_root_dir: runs/highd
  callbacks:
    # The best model by validation minFDE1 at 6 s...
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "best-{epoch}-{step}"
        monitor: val/minFDE1_6s
        mode: min
    # ...and the latest every epoch as last.ckpt, for --ckpt_path last after a kill (Lightning writes last.ckpt
    # only after a top-k save, so it must not hang on the monitored value improving).
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "latest-{epoch}-{step}"
        save_top_k: 1
        save_last: true
        every_n_epochs: 1
model:
  class_path: vrd_lightning.module.VRD
  init_args:
    horizon_s: 6.0
    model_dt_s: 0.1  # T=2, dt=0.1 s: the paper's headline row
    sequence_length: 2
    hidden_dim: 128
    eval_num_worlds: [1, 6]
data:
  class_path: datamodules.levelx_datamodule.HighDDataModule
  init_args:
    data_root: data/highd
    horizon_s: 6.0
    batch_size: 32
    window_stride_s: 1.0
    split_mode: time_blocks
    ego_selection: nearest_center
    test_split: test
