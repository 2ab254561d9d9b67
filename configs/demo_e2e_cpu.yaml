# DeMo-E2E++, the embedded default of `python tools/train_e2e.py`: the paper's architecture at CPU sizes, so that
# training on the synthetic navtrain scenes (10 epochs) takes about 8 minutes on 2 CPU cores
# (tools/bench_planner.py measures the step time). The paper setting is configs/demo_e2e.yaml.
base: demo_e2e.yaml
lr: 1.0e-3
weight_decay: 1.0e-4

encoder:
  backbone_channels: [16, 32, 64, 128]   # narrow ResNets, one block per stage
  backbone_depths: [1, 1, 1, 1]
  camera_width: 256
  camera_height: 64
  pixels_per_meter: 2.0    # 128 x 128 LiDAR raster -> 4 x 4 BEV tokens, 32 x 32 FPN map
  n_head: 2
  d_model: 64
  tf_d_ffn: 128
  tf_num_layers: 2
  tf_num_head: 4
  bev_features_channels: 32
  bev_pixel_width: 64      # the BEV semantic target at 1 m per pixel
  bev_pixel_height: 32
  bev_pixel_size: 1.0

planner:
  d_model: 64
  num_modes: 8
  num_heads: 4
  ffn_dim: 128
  dropout: 0.0
  state_cross_layers: 1
  state_mamba_layers: 1
  mode_cross_layers: 1
  mode_self_layers: 1
  hybrid_layers: 2
  # Chosen on navval over three seeds (docs/cpu_recipe.md, 'Choices made on validation'): without the deformable
  # attention over the BEV map the planner scores 68.7 +- 2.0 against 64.5 +- 0.9 (paired +4.2 [+0.2, +8.1]): ten
  # epochs do not teach the dense BEV map enough for its sampled features to pay. The paper setting keeps it.
  deformable_attention: false
  deform_heads: 4          # used only with deformable_attention: true
  deform_points: 4
  bev_channels: 32
  ego_norm: true           # F_ego LayerNorm'd: raw status (m/s, one-hot) + the encoder's ego query
  motion_prior: constant_velocity   # heads predict offsets from the constant-velocity rollout (anchor prior)
  # Chosen on navval (docs/cpu_recipe.md, 'Choices made on validation'): the modes' own PDM sub-scores, scored at
  # every training step, train per-sub-score heads that also read the perception along each mode; the driven mode
  # is the one with the best predicted score (imitation weight 0: 63.6 vs 61.8 with weight 1 on navval).
  pdm_scoring: v1.1
  pdm_targets: modes
  perception_features: true
  selection_imitation_weight: 0.0

# Loss weights for 10 CPU epochs from scratch (the paper's equal weights: configs/demo_e2e.yaml), chosen on navval
# over two seeds (docs/cpu_recipe.md, 'Training hyperparameters, re-derived on navval'): mean 64.5 against 63.1 with
# equal weights. The box L1 (~10) otherwise dominates the shared encoder's gradient; the BEV semantic map teaches it
# the drivable area; the score weight makes the mode choice learn.
loss:
  agent_weight: 0.1
  bev_weight: 2.0
  score_weight: 3.0

train:
  epochs: 10               # ~65 s/epoch on the 1,296 synthetic navtrain scenes on one free core; what the main
                           # job's 30 minutes allow (not re-swept on navval; the navval curves peak at epochs 4-8)
  monitor: val_pdms        # best.pt by the PDM score of the navval scenes after each epoch (the main job's
  monitor_mode: max        # val_split), not by a loss
  batch_size: 16
  lr_schedule: cosine
  warmup_epochs: 0.25
