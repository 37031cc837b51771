task: stack
network: hpga_u
seed: 0
device: cpu
backend: native
out_dir: runs/experiments/fidelity-final-stack-cpu/stack-hpga_u-s0
cpu_threads: 0
resume: false
overwrite: false
data:
  path: data/stack.hdf5
  episodes: null
  generate: null
  generate_workers: 2
  obs_horizon: 2
  pred_horizon: 16
  action_horizon: 8
  split: null
  val_path: data/stack-val-200000.hdf5
  synthetic: false
  synthetic_episodes: 8
  condition: state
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
  transformer:
    n_layer: 4
    n_head: 4
    n_emb: 128
    p_drop_emb: 0.0
    p_drop_attn: 0.3
    causal_attn: true
    n_cond_layers: 0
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
  pgatr_denoiser:
    hidden_mv_channels: 16
    hidden_s_channels: 64
    num_blocks: 4
    num_heads: 4
    multi_query: false
    distance_aware: true
  codec:
    hidden_dim: 256
    num_layers: 2
    num_heads: 4
  decoder_residual: true
  decoder_identity_init: true
  flat_normalizer: minmax
diffusion:
  num_train_steps: 100
  beta_schedule: squaredcos_cap_v2
  clip_sample: true
  clip_sample_range: 1.0
  sampler: ddpm
  num_inference_steps: 100
  timestep_spacing: leading
  eta: 0.25
  eta_mask: denoised
  detach_decoder_input: false
  active_blades_only: true
  denoiser_channels: diffused
  clip_decoder_input: true
  decode_masked_only: true
  decode_cap_sigma: 6.0
  latent_norm: true
  decoder_loss_over: diffused
train:
  epochs: 30
  batch_size: 256
  lr: 0.0001
  weight_decay: 1.0e-06
  betas:
  - 0.95
  - 0.999
  warmup_steps: 500
  lr_schedule: cosine
  grad_clip_norm: 0.0
  ema: true
  ema_power: 0.75
  ema_max: 0.9999
  amp: none
  compile: false
  cuda_graph: null
  fp32_precision: torch
  fused_blocks: null
  log_every: 50
  val_samples: 2048
  checkpoint_every: 1
  eval_every: 0
  export_every: 0
  max_steps_per_epoch: 0
  progress: false
  tensorboard: false
  export_shard_mib: 16.0
  export_dtype: float32
eval:
  rollouts: 50
  workers: 2
  batch: 8
  seed0: 0
  max_steps: null
  after_training: false
  video: 0
