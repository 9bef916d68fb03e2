# VRD on a mixture: Argoverse 2 and inD (add rounD, exiD, highD or INTERACTION the same way). Training draws scenes
# by `weights`; validation and test score each dataset on its own, with metrics prefixed by its name
# (val/av2/minFDE1_6s, val/ind/minFDE1_6s; `--metrics_out` keys av2/minFDE1_6s, ...). Every dataset must share the
# history and horizon (10 Hz, 4 s observed, 6 s here) and the encoder's input settings (map_radius_m,
# max_polyline_points, include_lane_boundaries, use_map); `vrd export` records those, with the map rule of the dataset
# of largest weight.
#   vrd fit  --config configs/mixed.yaml
#   vrd test --config configs/mixed.yaml --ckpt_path runs/mixed/lightning_logs/version_0/checkpoints/last.ckpt --metrics_out m.json
seed_everything: 0
trainer:
  max_epochs: 70  # the paper's main runs
  accelerator: auto
  devices: auto
  gradient_clip_val: 5.0
  default_root_dir: runs/mixed
  callbacks:
    # The best model by validation minFDE1 at 6 s on AV2...
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "best-{epoch}-{step}"
        monitor: val/av2/minFDE1_6s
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
  class_path: datamodules.mixed.MixedDataModule
  init_args:
    batch_size: 32
    weights:
      av2: 0.7
      ind: 0.3
    datasets:
      av2:
        class_path: datamodules.av2_datamodule.Av2DataModule
        init_args:
          data_root: data/av2
          horizon_s: 6.0
          batch_size: 32
      ind:
        class_path: datamodules.ind_datamodule.InDDataModule
        init_args:
          data_root: data/ind
          horizon_s: 6.0
          batch_size: 32
          test_split: test
