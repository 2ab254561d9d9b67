# NAVSIM's ego-status MLP baseline: [vx, vy, ax, ay, driving command] of the current frame -> 8 poses.
agent: ego_mlp
checkpoint_path: null
hidden_layer_dim: 512
lr: 1.0e-4
num_poses: 8
