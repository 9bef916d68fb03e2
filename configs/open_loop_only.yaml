# Overlay: the paper's control, trained open loop only (no dream phase).
#   vrd fit --config configs/av2.yaml --config configs/open_loop_only.yaml
model:
  init_args:
    schedule: open_loop_only
trainer:
  default_root_dir: runs/open_loop_only
