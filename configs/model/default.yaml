# D2P (full model) sized for a 2-core CPU: the dataclass defaults of PlannerConfig, written out.
# Goal: >= 200 training samples/s (fp32, batch 64) and <= 10 ms forward at batch 1 on 2 CPU cores;
# measured numbers: `d2p-rl bench planner` (d2p_rl.model.bench) and the closing note of issue 4.
name: default
fusion: planning
head: ar
d_model: 64
waypoint_scale: 10.0
ego_encoder: {channels: [32, 32], strides: [4, 1]}     # 64x64 raster -> 32 x 16x16 per frame
road_encoder: {channels: [32, 32], strides: [4, 1]}
purify: {kind: topk, alpha: 0.1}                       # keeps ceil(0.1 * 32) = 4 road channels
warp: {mode: bilinear}
ego_motion: {variant: 2plus1d, channels: [32], strides: [2], out_channels: 64}   # -> 64 x 8x8
road_motion: {variant: 2plus1d, channels: [32], strides: [2], out_channels: 64}
ego_tokenizer: {stride: 2, n_tokens: 8, n_heads: 4, ffn: {kind: moe, hidden: 128, n_experts: 6, top_k: 3}}
road_tokenizer: {stride: 2, n_tokens: 8, n_heads: 4, ffn: {kind: moe, hidden: 128, n_experts: 6, top_k: 3}}
decoder: {n_layers: 2, n_heads: 4, ffn_hidden: 128, positions: learned}
mlp_head: {hidden: 128, n_layers: 2}
