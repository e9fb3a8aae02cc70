"""The Ray backend of the large-n routes gives the local backend's bits (local Ray, 2 CPUs)."""

import numpy as np
import pytest

from focus_rs import discover_structure

ray = pytest.importorskip("ray", reason="needs ray (the `distributed` extra), which scripts/test.sh installs")


@pytest.mark.parametrize(
    ("route", "n", "data_seed", "local_options"),
    [
        ("block", 2000, 0, {"block_size": 100, "n_jobs": 1}),
        ("residual", 1500, 1, {"n_jobs": 2}),
    ],
)
def test_ray_backend_equals_local_backend(route, n, data_seed, local_options):
    rng = np.random.default_rng(data_seed)
    s = rng.uniform(-1.5, 1.5, size=(n, 2))
    a = rng.uniform(-1, 1, size=(n, 1))
    nxt = np.column_stack([0.8 * s[:, 0] + 0.8 * a[:, 0], np.sin(s[:, 1]) + 0.1 * s[:, 0]])
    nxt += 0.2 * rng.standard_normal(nxt.shape)
    local = discover_structure(s, a, nxt, large_n=route, seed=3, **local_options)
    remote_options = {key: value for key, value in local_options.items() if key != "n_jobs"}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        remote = discover_structure(s, a, nxt, large_n=route, seed=3, backend="ray", **remote_options)
    finally:
        ray.shutdown()
    assert np.array_equal(local.pvalues, remote.pvalues)
    assert np.array_equal(local.statistics, remote.statistics)
    assert np.array_equal(local.mask, remote.mask)
