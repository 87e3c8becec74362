"""Route geometry: the vectorised arclength lookup the expert plans with is the scalar one."""

import numpy as np

from d2p_rl.envs import parallel_env


def test_points_at_equals_point_at_bit_for_bit():
    env = parallel_env(n_vehicles=3, scenario="unprotected_left")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for v in env.vehicles.values():
        r = v.route
        # inside the route, on its polyline knots, and clamped beyond both ends
        s = np.concatenate([rng.uniform(-5.0, r.length + 5.0, 200), r.cumlen[:5], [0.0, r.length, -1.0, 1e6]])
        many = r.points_at(s)
        assert many.shape == (len(s), 2)
        one = np.stack([r.point_at(x) for x in s])
        np.testing.assert_array_equal(many, one)  # the same floats, not only close
        np.testing.assert_allclose(r.points_at([-3.0, r.length + 3.0]), r.polyline[[0, -1]], atol=1e-9)
