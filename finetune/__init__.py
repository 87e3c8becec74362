"""``d2p_rl.finetune``: PPO fine-tuning of the planner's AR decoder and MoE routers with torchrl (DESIGN section 6)."""
