# Overlay: 3 candidate plans with a score each (decoder.n_modes; winner-takes-all imitation, the best-scored
# plan drives), e.g. "default+modes3" (`d2p-rl imitate "model=[default,modes3]"`).
name: modes3
decoder: {n_modes: 3}
