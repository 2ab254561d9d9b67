# NAVSIM's TransFuser, paper setting (navsim/agents/transfuser/transfuser_config.py; ~56M parameters).
# Every key is validated: an unknown key is an error. Override any of them on the command line as key=value.
agent: transfuser
checkpoint_path: null          # ours (checkpoints/*.pt) or NAVSIM's Lightning .ckpt; loaded with weights_only=True
lr: 1.0e-4                     # Adam, no weight decay, no scheduler

# backbones (timm); NAVSIM's image branch is ImageNet-pretrained: set pretrained: true (+ pretrained_path for a
# local weights file, e.g. timm's resnet34 .safetensors) to match it
image_architecture: resnet34
lidar_architecture: resnet34
pretrained: false
pretrained_path: null
backbone_channels: null        # null = the architecture's widths (64, 128, 256, 512)
backbone_stem_width: null      # deep-stem architectures only (resnet34d...); the 7x7 stem is always 64 wide
backbone_depths: null          # null = the architecture's blocks per stage (3, 4, 6, 3)
latent: false                  # true = Latent TransFuser (no LiDAR; a learned BEV latent)
latent_rad_thresh: 1.3962634015954636   # 4 pi / 9: LTF counts only boxes within +-80 deg ahead as positives

# LiDAR raster: (max - min) * pixels_per_meter bins per axis (256 x 256 of 0.25 m)
max_height_lidar: 100.0
pixels_per_meter: 4.0
hist_max_per_pixel: 5
lidar_min_x: -32.0
lidar_max_x: 32.0
lidar_min_y: -32.0
lidar_max_y: 32.0
lidar_split_height: 0.2
use_ground_plane: false

# camera: L0 | F0 | R0 stitch resized to this size (multiples of 32)
camera_width: 1024
camera_height: 256

# GPT fusion (4 scales; anchors = feature grid at stride 32)
block_exp: 4
n_layer: 2
n_head: 4
embd_pdrop: 0.1
resid_pdrop: 0.1
attn_pdrop: 0.1

# perception decoder over 64 BEV tokens + 1 status token, 1 ego + 30 agent queries
d_model: 256
tf_d_ffn: 1024
tf_num_layers: 3
tf_num_head: 8
tf_dropout: 0.0
num_bounding_boxes: 30
num_poses: 8

# loss weights
trajectory_weight: 10.0
agent_class_weight: 10.0
agent_box_weight: 1.0
bev_semantic_weight: 10.0

# BEV semantic map target / head: 7 classes, front half (x 0..32 m) at 0.25 m
num_bev_classes: 7
bev_pixel_width: 256
bev_pixel_height: 128
bev_pixel_size: 0.25
bev_features_channels: 64
bev_down_sample_factor: 4
bev_upsample_factor: 2
bev_semantic_layout: navsim    # navsim: the head reads the whole +-32 m map (NAVSIM's checkpoints need it); aligned: only x >= 0

# beyond NAVSIM (off here; NAVSIM's checkpoints load only without them): stacked LiDAR sweeps, occupancy forecast,
# dense (CenterNet-style) agent detection on the LiDAR stem (docs/model.md, 'Dense agent detection')
lidar_seq_len: 1
occupancy_forecast: false
occupancy_weight: 10.0
dense_detection: false
dense_detection_channels: 32
dense_detection_targets: 64
dense_detections: 32
dense_detection_weight: 1.0
