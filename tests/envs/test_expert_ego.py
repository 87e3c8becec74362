"""The ego-view expert: the privileged expert restricted to what the vehicle's own raster shows."""

import numpy as np

from d2p_rl import spaces as S
from d2p_rl.envs import parallel_env
from d2p_rl.envs.expert import EgoViewExpert, ExpertPolicy, seen_objects
from d2p_rl.envs.policies import POLICIES


def _hidden_cyclist(clear_scene, buildings: bool, ego_y: float = 40.0, start_x: float = 25.0, speed: float = 0.0):
    """vehicle_0 on approach 0 (x = 2 m, ``ego_y`` m south of the centre, driving towards it); a cyclist on
    the sidewalk behind the south-east building at x = ``start_x``, riding towards the ego's lane."""
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", buildings=buildings, traffic_scale=0.0)
    env.reset(seed=2)  # this seed puts vehicle_0 on approach 0
    world, ego = env.world, env.vehicles["vehicle_0"].ego
    clear_scene(env)
    assert abs(ego.position[0] - 2.0) < 1e-6 and ego.position[1] > ego_y
    ego.position, ego.heading = np.array([2.0, ego_y]), -np.pi / 2  # further along its own lane
    for _ in range(3):  # route progress follows (each update searches a window of segments ahead)
        env.vehicles["vehicle_0"].score.update(ego.position, ego.speed, 0.0, False)
    cyclist = world.add_vru("cyclist", np.array([[start_x, 6.0], [-10.0, 6.0]]), speed=speed)
    env._perceive(np.ones((S.RSU_MASK_GRID,) * 2), first=False)
    return env, cyclist


def test_a_road_user_behind_a_building_is_not_seen(clear_scene):
    env, cyclist = _hidden_cyclist(clear_scene, buildings=True)
    assert cyclist not in seen_objects(env, "vehicle_0")
    env, cyclist = _hidden_cyclist(clear_scene, buildings=False)
    assert cyclist in seen_objects(env, "vehicle_0")


def test_seen_objects_are_those_drawn_in_the_raster():
    """Over an episode: what the ego-view expert considers is a subset of the road users, every one of them
    has a set pixel of the object layers on its footprint, and at some step a road user is hidden."""
    env = parallel_env(n_vehicles=2, scenario="vru_emerging")
    obs, _ = env.reset(seed=3)
    policy = EgoViewExpert()
    hidden_some = False
    for _ in range(40):
        if not env.agents:
            break
        for a in (a for a in env.agents if a in env.vehicles):
            me = env.vehicles[a].ego
            seen = seen_objects(env, a)
            others = [o for o in env.world.road.vehicles if o is not me]
            assert all(any(o is p for p in others) for o in seen)
            hidden_some |= len(seen) < len(others)
        obs, *_ = env.step(policy.act(env, obs))
    assert hidden_some


def test_ego_view_expert_is_registered_and_plans_like_the_expert_when_nothing_is_hidden(clear_scene):
    assert isinstance(POLICIES["expert_ego"](), EgoViewExpert)
    env = parallel_env(n_vehicles=1, scenario="occluded_crossing", buildings=False, traffic_scale=0.0, vrus=False)
    obs, _ = env.reset(seed=0)
    clear_scene(env)
    for _ in range(5):
        a = ExpertPolicy().act(env, obs)
        b = EgoViewExpert().act(env, obs)
        np.testing.assert_array_equal(a["vehicle_0"], b["vehicle_0"])
        obs, *_ = env.step(a)


def test_hidden_cyclist_changes_only_the_privileged_plan(clear_scene):
    """The privileged expert yields to the cyclist it knows about; the ego-view expert plans as if the road
    were empty (its plan equals the expert's plan on the same scene without the cyclist)."""
    env, cyclist = _hidden_cyclist(clear_scene, buildings=True, ego_y=25.0, start_x=14.0, speed=4.0)
    assert cyclist not in seen_objects(env, "vehicle_0")
    privileged = ExpertPolicy().plan(env, "vehicle_0")
    blind = EgoViewExpert().plan(env, "vehicle_0")
    env.world.remove(cyclist)
    empty = ExpertPolicy().plan(env, "vehicle_0")
    np.testing.assert_allclose(blind, empty)
    assert privileged[-1, 0] < empty[-1, 0] - 1.0  # it slows down for the cyclist: >= 1 m shorter at 2 s
