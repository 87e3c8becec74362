# Single-agent baseline: the ego stream only, the RSU observation is ignored.
name: single
fusion: none
