# D2P with the auxiliary road-occupancy head (d2p_rl/model/road_aux.py): a linear read-out of the road tokens
# predicts which 6 m cells of the ego grid hold the vehicles and pedestrians / cyclists the RSU sees now, trained
# beside the plan loss with weight loss.road_aux_weight. Compose onto a size: `model=[default,road_aux]`.
name: road_aux
road_aux: {channels: [vehicles, vrus]}
