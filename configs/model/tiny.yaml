# Smallest planner that exercises every part: for tests and smoke runs.
name: tiny
d_model: 16
ego_encoder: {channels: [8], strides: [4]}
road_encoder: {channels: [8], strides: [4]}
ego_motion: {channels: [8], strides: [2], out_channels: 16}
road_motion: {channels: [8], strides: [2], out_channels: 16}
ego_tokenizer: {stride: 2, n_tokens: 2, n_heads: 2, ffn: {hidden: 16}}
road_tokenizer: {stride: 2, n_tokens: 2, n_heads: 2, ffn: {hidden: 16}}
decoder: {n_layers: 1, n_heads: 2, ffn_hidden: 16}
mlp_head: {hidden: 16}
