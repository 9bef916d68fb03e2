# Paper ablation: RSSM sequence length T=4, step dt=0.2 s.
#   vrd fit --config configs/av2.yaml --config configs/ablation/T4_dt0.2.yaml
model:
  init_args:
    sequence_length: 4
    model_dt_s: 0.2
trainer:
  max_epochs: 30  # the paper's ablation runs
  default_root_dir: runs/ablation/T4_dt0.2
data:
  init_args:
    # The paper scores its ablations on 7,500 validation scenarios: a fixed subset (datamodules.base.eval_subset).
    limit_eval_scenarios: 7500
