# Paper ablation: RSSM sequence length T=2, step dt=0.5 s.
#   vrd fit --config configs/av2.yaml --config configs/ablation/T2_dt0.5.yaml
model:
  init_args:
    sequence_length: 2
    model_dt_s: 0.5
trainer:
  max_epochs: 30  # the paper's ablation runs
  default_root_dir: runs/ablation/T2_dt0.5
data:
  init_args:
    # The paper scores its ablations on 7,500 validation scenarios: a fixed subset (datamodules.base.eval_subset).
    limit_eval_scenarios: 7500
