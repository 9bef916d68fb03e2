# Overlay for a 3 s horizon: vrd fit --config configs/av2.yaml --config configs/horizon_3s.yaml
model:
  init_args:
    horizon_s: 3.0
data:
  init_args:
    horizon_s: 3.0
trainer:
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        save_last: true
        monitor: val/minFDE1_3s
        mode: min
