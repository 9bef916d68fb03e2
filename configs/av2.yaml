# VRD on Argoverse 2 (a real download, or `vrd generate av2` output): 4 s observed, 6 s dreamed.
#   vrd fit  --config configs/av2.yaml --data.data_root /path/to/av2
#   vrd test --config configs/av2.yaml --data.data_root /path/to/av2 --ckpt_path last --metrics_out m.json
seed_everything: 0
trainer:
  max_epochs: 70  # the paper's main runs
  accelerator: auto
  devices: auto
  gradient_clip_val: 5.0
  default_root_dir: runs/av2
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
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
model:
  class_path: vrd_lightning.module.VRD
  init_args:
    horizon_s: 6.0
    model_dt_s: 0.1  # T=2, dt=0.1 s: the paper's headline row (Table I, Table III)
    sequence_length: 2
    hidden_dim: 128
    eval_num_worlds: [1, 6]
data:
  class_path: datamodules.av2_datamodule.Av2DataModule
  init_args:
    data_root: data/av2
    horizon_s: 6.0
    batch_size: 32
    test_split: val
