# TransFuser sized for a 2-core CPU: same architecture and output shapes (64 BEV tokens, 64x64 FPN map,
# 128x256 BEV map), narrower ResNets with one block per stage, half-resolution camera stitch, d_model 128.
base: transfuser.yaml
camera_width: 512
camera_height: 128
backbone_channels: [16, 32, 64, 128]
backbone_depths: [1, 1, 1, 1]
d_model: 128
tf_d_ffn: 256
