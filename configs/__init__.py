"""YAML configurations, one file per named setting; shipped as package data of ``d2p_rl.configs``."""
