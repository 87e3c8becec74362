# D2P (full model) sized for a 2-core CPU: the dataclass defaults of PlannerConfig, written out.
# Goal: >= 200 training samples/s (fp32, batch 64) and <= 10 ms forward at batch 1 on 2 CPU cores;
# measured with `d2p-rl bench planner` (d2p_rl.model.bench); numbers in the closing note of issue 4.
# The encoder is one 4x4 patch conv: a 3x3 conv after it cost a third of the training throughput
# (A/B on this CPU) for little capacity; the MotionNetwork and tokenizers do the spatial mixing.
name: default
fusion: planning
head: ar
d_model: 96
waypoint_scale: 10.0
ego_encoder: {channels: [32], strides: [4]}      # 64x64 raster -> 32 x 16x16 per frame
road_encoder: {channels: [32], strides: [4]}
purify: {kind: topk, alpha: 0.1}                 # keeps ceil(0.1 * 32) = 4 road channels
warp: {mode: bilinear}
ego_motion: {variant: 2plus1d, channels: [32], strides: [2], out_channels: 64}   # -> 64 x 8x8
road_motion: {variant: 2plus1d, channels: [32], strides: [2], out_channels: 64}
ego_tokenizer: {stride: 2, n_tokens: 8, n_heads: 4, ffn: {kind: moe, hidden: 192, n_experts: 6, top_k: 3}}
road_tokenizer: {stride: 2, n_tokens: 8, n_heads: 4, ffn: {kind: moe, hidden: 192, n_experts: 6, top_k: 3}}
decoder: {n_layers: 2, n_heads: 4, ffn_hidden: 192, positions: learned}
mlp_head: {hidden: 192, n_layers: 2}
