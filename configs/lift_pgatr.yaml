# Generated from hpga_fast.config.paper_preset('lift', 'pgatr'); tests check they stay equal.
task: lift
network: pgatr
data:
  obs_horizon: 2
  pred_horizon: 16
  action_horizon: 8
model:
  pgatr_denoiser:
    hidden_mv_channels: 64
    hidden_s_channels: 128
    num_blocks: 8
    num_heads: 8
    multi_query: false
    distance_aware: true
diffusion:
  num_train_steps: 100
  beta_schedule: squaredcos_cap_v2
  clip_sample: true
  sampler: ddpm
  num_inference_steps: 100
  eta: 0.25
train:
  epochs: 80
  batch_size: 256
  lr: 0.0001
  weight_decay: 1.0e-06
  warmup_steps: 500
  ema: true
  eval_every: 0
eval:
  rollouts: 50
