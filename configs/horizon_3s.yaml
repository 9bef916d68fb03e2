# Overlay for a 3 s horizon: vrd fit --config configs/av2.yaml --config configs/horizon_3s.yaml
model:
  init_args:
    horizon_s: 3.0
data:
  init_args:
    horizon_s: 3.0
trainer:
  callbacks:
    # The best model by validation minFDE1 at 3 s...
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "best-{epoch}-{step}"
        monitor: val/minFDE1_3s
        mode: min
    # ...and the latest every epoch as last.ckpt, for --ckpt_path last after a kill (Lightning writes last.ckpt
    # only after a top-k save, so it must not hang on the monitored value improving).
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: "latest-{epoch}-{step}"
        save_top_k: 1
        save_last: true
        every_n_epochs: 1
    # (A list given again replaces the base config's: av2.yaml's learning-rate monitor is kept here.)
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step
