# README's first command: `vrd demo --config configs/demo.yaml`.
# Generates Argoverse 2-format traffic (if missing), trains VRD and its open-loop-only control on 2 CPU cores through
# `vrd fit --config <fit_config>`, tests both and constant velocity on the same generated split with
# `vrd test --ckpt_path`, and draws dreamed rollouts.
fit_config: configs/demo_fit.yaml
num_scenarios: 1200
seed: 0
output_dir: runs/demo
torch_threads: 2
num_plots: 4
# The control: the same config with schedule open_loop_only, on a smaller budget (it only has to show the drift;
# the demo prints each run's steps). The time goes to VRD.
control_max_epochs: 6
control_max_minutes: 1.5
