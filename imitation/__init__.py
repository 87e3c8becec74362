"""``d2p_rl.imitation``: expert data collection and L1 imitation training (DESIGN section 5)."""
