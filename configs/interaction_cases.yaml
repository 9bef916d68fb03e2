# VRD on the INTERACTION challenge's cases (data_root/{train,val,test_multi-agent}/<SCENARIO>_*.csv + maps/):
# 1 s observed (10 frames; the model's 4 s history is masked before them) and 3 s to predict. `test` scores the
# release's val split; its test split has no ground truth (`vrd predict`).
#   vrd fit  --config configs/interaction_cases.yaml --data.data_root /path/to/INTERACTION-Dataset-DR-multi-v1_2
#   vrd test --config configs/interaction_cases.yaml --data.data_root /path/to/... --model=ConstantVelocity --metrics_out cv.json
seed_everything: 0
trainer:
  max_epochs: 70  # the paper's main runs
  accelerator: auto
  devices: auto
  gradient_clip_val: 5.0
  default_root_dir: runs/interaction_cases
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
model:
  class_path: vrd_lightning.module.VRD
  init_args:
    horizon_s: 3.0
    model_dt_s: 0.1  # T=2, dt=0.1 s: the paper's headline row
    sequence_length: 2
    hidden_dim: 128
    eval_num_worlds: [1, 6]
data:
  class_path: datamodules.interaction_datamodule.InteractionDataModule
  init_args:
    data_root: data/interaction_multi
    layout: cases
    horizon_s: 3.0
    num_observed_frames: 10
    batch_size: 32
    test_split: val
