# The auxiliary ego-occupancy head (d2p_rl/model/ego_aux.py), for any planner: a linear read-out of the ego tokens
# predicts which 6 m cells of the ego grid hold the pedestrians / cyclists of the ego stream's input (newest
# frame; with d2p_late the RSU's drawn in), trained beside the plan loss with weight loss.ego_aux_weight, so every
# weight init gets a gradient to keep them in the tokens. Compose onto a size:
# `model=[default,d2p_late,ego_aux]`, `model=[default,single,ego_aux]`.
name: ego_aux
ego_aux: {channels: [vrus]}
