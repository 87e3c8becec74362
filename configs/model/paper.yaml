# The paper's sizes, for GPUs: d = 256, 256-channel MotionNetwork output (3D convolutions, as the paper),
# 6 experts / top-3 in both tokenizers, alpha = 10 % purification. The paper gives no token counts,
# encoder width or layer count; k_e = k_r = 16 tokens and 4 decoder layers are our choice.
name: paper
d_model: 256
ego_encoder: {channels: [64, 128], strides: [2, 1]}
road_encoder: {channels: [64, 128], strides: [2, 1]}
purify: {kind: topk, alpha: 0.1}
ego_motion: {variant: 3d, channels: [128, 256], strides: [2, 1], out_channels: 256}
road_motion: {variant: 3d, channels: [128, 256], strides: [2, 1], out_channels: 256}
ego_tokenizer: {stride: 2, n_tokens: 16, n_heads: 8, ffn: {kind: moe, hidden: 1024, n_experts: 6, top_k: 3}}
road_tokenizer: {stride: 2, n_tokens: 16, n_heads: 8, ffn: {kind: moe, hidden: 1024, n_experts: 6, top_k: 3}}
decoder: {n_layers: 4, n_heads: 8, ffn_hidden: 1024, positions: learned}
mlp_head: {hidden: 512, n_layers: 2}
