"""Fixtures of the env tests."""

import pytest


def _clear(env) -> None:
    """Remove every road user but the connected vehicles and drop the scheduled spawns: a hand-built scene
    starts from the road, the buildings and the vehicles' routes only."""
    world = env.world
    egos = {id(v.ego) for v in env.vehicles.values()}
    for v in [v for v in world.road.vehicles if id(v) not in egos]:
        world.remove(v)
    env._pending_cars, env._pending_vrus = [], []


@pytest.fixture
def clear_scene():
    """``clear_scene(env)``: empty a freshly reset env of everything but its connected vehicles."""
    return _clear
