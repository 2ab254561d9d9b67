# NAVSIM's Latent TransFuser: TransFuser without LiDAR (a learned latent replaces the LiDAR raster).
base: transfuser.yaml
agent: ltf
latent: true
