# Ablation "w/o Autoregressive Decoder": masked mean of the context tokens -> MLP -> T_f x 2 waypoints.
name: no_ar
head: mlp
