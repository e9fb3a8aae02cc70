"""Learning-curve figure and CSV: the axis names the configured episodes; files are written like the rest of a run."""

import os

import matplotlib

from focus_rs.utils.curves import learning_curve_figure, plot_learning_curves, write_curve_csv

ROWS = [
    {"steps": 100, "eval_return_mean": 1.0, "eval_return_std": 0.5},
    {"steps": 200, "eval_return_mean": 2.0, "eval_return_std": 0.4},
]


def test_the_return_axis_names_the_configured_evaluation_episodes():
    for episodes, words in ((3, "3 episodes"), (1, "1 episode,"), (25, "25 episodes")):
        fig = learning_curve_figure({"FOCUS": ROWS}, "t", (0.0, 10.0), eval_episodes=episodes)
        assert words in fig.axes[0].get_ylabel()
    assert "episode" not in learning_curve_figure({"FOCUS": ROWS}, "t").axes[0].get_ylabel()


def test_files_get_the_permissions_of_a_plain_open_and_the_backend_is_kept(tmp_path):
    backend = matplotlib.get_backend()
    umask = os.umask(0o022)
    try:
        plot_learning_curves({"FOCUS": ROWS, "MOPO": []}, tmp_path / "curve.png", "t", eval_episodes=2)
        write_curve_csv(ROWS, tmp_path / "curve.csv")
    finally:
        os.umask(umask)
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "curve.csv").read_text().splitlines() == [
        "steps,eval_return_mean,eval_return_std",
        "100,1.0,0.5",
        "200,2.0,0.4",
    ]
    assert {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()} == {"curve.png": 0o644, "curve.csv": 0o644}
    assert matplotlib.get_backend() == backend
