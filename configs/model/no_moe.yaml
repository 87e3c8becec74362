# Ablation "w/o MoE Tokenizers": one dense SwiGLU MLP per tokenizer instead of 6 experts / top-3.
name: no_moe
ego_tokenizer: {ffn: {kind: dense}}
road_tokenizer: {ffn: {kind: dense}}
