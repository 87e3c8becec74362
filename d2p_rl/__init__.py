"""d2p-rl: planning-stage V2X fusion (Defer to Plan) with imitation and PPO fine-tuning."""

__version__ = "0.1.0"
