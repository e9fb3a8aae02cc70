"""`plot_density` draws on its own figure: the caller's matplotlib backend and pyplot state are kept."""

import subprocess
import sys
import textwrap


def test_plot_density_keeps_the_callers_backend_and_pyplot_figures(tmp_path):
    # A fresh interpreter, so the backend chosen here is not one an earlier test already fixed.
    code = textwrap.dedent(f"""
        import matplotlib
        matplotlib.use("svg")
        import matplotlib.pyplot as plt
        import numpy as np
        from focus_rs.data import TransitionDataset, plot_density

        rng = np.random.default_rng(0)
        n = 300
        obs = rng.normal(size=(n, 6)).astype(np.float32)
        ds = TransitionDataset(
            observations=obs, actions=rng.uniform(-1, 1, size=(n, 1)).astype(np.float32),
            rewards=np.zeros(n, np.float32),
            next_observations=obs, terminals=np.zeros(n, dtype=bool), timeouts=np.ones(n, dtype=bool),
            metadata={{"env_id": "focus_rs/CarDriving-v0", "kind": "random"}},
        )
        caller_figure = plt.figure()
        out = plot_density(ds, {str(tmp_path / "density.png")!r})
        assert out.read_bytes()[:8] == b"\\x89PNG\\r\\n\\x1a\\n"
        assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
        assert plt.get_fignums() == [caller_figure.number], plt.get_fignums()
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
