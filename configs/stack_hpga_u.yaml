# Generated from hpga_fast.config.paper_preset('stack', 'hpga_u'); tests check they stay equal.
task: stack
network: hpga_u
data:
  obs_horizon: 2
  pred_horizon: 16
  action_horizon: 8
model:
  unet:
    down_dims:
    - 128
    - 256
    - 512
    kernel_size: 5
    n_groups: 8
    step_embed_dim: 512
    cond_predict_scale: true
  encoder:
    hidden_mv_channels: 16
    hidden_s_channels: 32
    num_blocks: 2
    num_heads: 4
    multi_query: false
    distance_aware: true
  decoder:
    hidden_mv_channels: 16
    hidden_s_channels: 32
    num_blocks: 2
    num_heads: 4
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
  epochs: 30
  batch_size: 256
  lr: 0.0001
  weight_decay: 1.0e-06
  warmup_steps: 500
  ema: true
  eval_every: 0
eval:
  rollouts: 50
