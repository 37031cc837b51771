# Smoke-test sizes (hpga_fast.config.tiny_preset()): trains in seconds on a CPU.
data:
  synthetic: false
model:
  unet:
    down_dims:
    - 16
    - 32
    kernel_size: 5
    n_groups: 8
    step_embed_dim: 16
  transformer:
    n_layer: 1
    n_head: 2
    n_emb: 32
    p_drop_attn: 0.0
  encoder:
    hidden_mv_channels: 4
    hidden_s_channels: 8
    num_blocks: 1
    num_heads: 2
  decoder:
    hidden_mv_channels: 4
    hidden_s_channels: 8
    num_blocks: 1
    num_heads: 2
  pgatr_denoiser:
    hidden_mv_channels: 4
    hidden_s_channels: 8
    num_blocks: 1
    num_heads: 2
  codec:
    hidden_dim: 32
    num_layers: 1
    num_heads: 2
diffusion:
  num_inference_steps: 4
  sampler: ddim
train:
  epochs: 2
  batch_size: 32
  warmup_steps: 5
  log_every: 10
  max_steps_per_epoch: 20
eval:
  rollouts: 2
  after_training: false
