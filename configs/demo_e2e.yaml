# DeMo-E2E++ at the paper setting (docs/model.md): NAVSIM's TransFuser encoder + the decoupled DeMo planner.
# python tools/train_e2e.py config=configs/demo_e2e.yaml train.device=cuda
agent: demo_e2e
checkpoint_path: null
lr: 1.0e-4                 # AdamW (no decay on biases, norms, Mamba A_log / D)
weight_decay: 1.0e-4

encoder:                   # TransFuser keys (e2e/encoder.py TRANSFUSER_DEFAULTS, as in configs/transfuser.yaml)
  latent: false
  image_architecture: resnet34
  lidar_architecture: resnet34
  pretrained: false        # NAVSIM starts the image branch from ImageNet: set true + pretrained_path=<local file>
  pretrained_path: null
  camera_width: 1024
  camera_height: 256
  pixels_per_meter: 4.0    # 256 x 256 LiDAR raster over +-32 m -> 8 x 8 BEV tokens, 64 x 64 FPN map
  lidar_min_x: -32.0
  lidar_max_x: 32.0
  lidar_min_y: -32.0
  lidar_max_y: 32.0
  d_model: 256
  tf_d_ffn: 1024
  tf_num_layers: 3
  tf_num_head: 8
  num_bounding_boxes: 30
  num_poses: 8
  agent_class_weight: 10.0 # Hungarian matching cost of the agent loss (TransFuser's); the loss weights are below
  agent_box_weight: 1.0
  bev_features_channels: 64
  bev_pixel_width: 256
  bev_pixel_height: 128
  bev_pixel_size: 0.25

planner:                   # e2e/planner.py PLANNER_DEFAULTS
  d_model: 256             # = encoder.d_model
  num_modes: 20            # K
  num_poses: 8             # T = encoder.num_poses
  time_step: 0.5
  num_heads: 8
  ffn_dim: 1024
  dropout: 0.1
  norm_first: true
  state_cross_layers: 2
  state_mamba_layers: 2
  mode_cross_layers: 3
  mode_self_layers: 3
  hybrid_layers: 3
  deform_heads: 8
  deform_points: 4
  d_state: 16
  d_conv: 4
  expand: 2
  mamba_scan: auto
  bev_range: 32.0          # = the encoder's LiDAR range
  bev_channels: 64         # = encoder.bev_features_channels
  status_dim: 8
  use_ego_query: true

loss:                      # L = L_bev + L_agent + L_ts + L_m + L_final, equal weights as in the paper
  bev_weight: 1.0
  agent_weight: 1.0
  ts_weight: 1.0
  mode_weight: 1.0
  final_weight: 1.0
  score_weight: 1.0
  score_label_smoothing: 0.0

train:
  epochs: 100
  batch_size: 16
