"""`Policy`: predictions equal to the agent's, a tensors-only file, weights-only loading, typed usage."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="needs torch (the `rl` extra), which scripts/test.sh installs")

import focus_rs  # noqa: E402
from focus_rs.policies import Policy, PolicyFileError, SACAgent, SACConfig, load_policy  # noqa: E402
from focus_rs.utils.checkpoint import atomic_save  # noqa: E402

OBS_DIM, ACT_DIM = 5, 2
LOW, HIGH = np.array([-1.0, -3.0]), np.array([2.0, 3.0])


def _trained_agent(seed=3, updates=5):
    """An agent whose actor has moved away from its initialisation (a few SAC updates)."""
    agent = SACAgent(OBS_DIM, ACT_DIM, LOW, HIGH, SACConfig(hidden_sizes=(32, 16)), seed=seed)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(updates):
        n = 64
        batch = {
            "observations": torch.randn(n, OBS_DIM, generator=gen),
            "actions": torch.rand(n, ACT_DIM, generator=gen) * 2 - 1,
            "rewards": torch.randn(n, generator=gen),
            "next_observations": torch.randn(n, OBS_DIM, generator=gen),
            "terminals": torch.zeros(n),
        }
        agent.update(batch)
    return agent


def _observations(n=50, seed=0):
    # Large observations push tanh into saturation, so the bound clipping is exercised too.
    return np.random.default_rng(seed).normal(scale=4.0, size=(n, OBS_DIM))


def test_predict_equals_agent_act_single_and_batch():
    agent = _trained_agent()
    policy = Policy.from_agent(agent)
    obs = _observations()
    np.testing.assert_array_equal(policy.predict(obs), agent.act(obs, deterministic=True))
    single = policy.predict(obs[7])
    assert single.shape == (ACT_DIM,)
    np.testing.assert_array_equal(single, agent.act(obs[7], deterministic=True))
    assert policy.predict(obs).shape == (len(obs), ACT_DIM)
    assert np.all(policy.predict(obs) >= LOW) and np.all(policy.predict(obs) <= HIGH)


def test_stochastic_predict_matches_the_agent_with_the_same_seed_and_differs_from_the_mean():
    agent = _trained_agent()
    policy = Policy.from_agent(agent, seed=11)
    agent.reseed_sampling(11)
    obs = _observations(20)
    sampled = policy.predict(obs, deterministic=False)
    np.testing.assert_array_equal(sampled, agent.act(obs, deterministic=False))
    assert not np.allclose(sampled, policy.predict(obs))
    assert np.all(sampled >= LOW) and np.all(sampled <= HIGH)


def test_from_agent_copies_the_weights():
    agent = _trained_agent()
    policy = Policy.from_agent(agent)
    before = policy.predict(_observations())
    # Changing the agent afterwards (further training) must not change the exported policy.
    with torch.no_grad():
        for parameter in agent.actor.parameters():
            parameter.add_(1.0)
    np.testing.assert_array_equal(policy.predict(_observations()), before)


def test_save_load_round_trip_and_metadata(tmp_path):
    agent = _trained_agent()
    policy = Policy.from_agent(agent, env_id="focus_rs/CarDriving-v0", metadata={"algo": "focus", "seed": np.int64(3)})
    path = policy.save(tmp_path / "policy.pt")
    loaded = Policy.load(path)
    obs = _observations()
    np.testing.assert_array_equal(loaded.predict(obs), policy.predict(obs))
    assert loaded.obs_dim == OBS_DIM and loaded.act_dim == ACT_DIM
    np.testing.assert_array_equal(loaded.action_low, LOW)
    np.testing.assert_array_equal(loaded.action_high, HIGH)
    assert loaded.hidden_sizes == (32, 16)
    assert loaded.env_id == "focus_rs/CarDriving-v0"
    assert loaded.metadata == {"algo": "focus", "seed": 3}
    # A run directory works as well as the file itself.
    np.testing.assert_array_equal(load_policy(tmp_path).predict(obs), policy.predict(obs))
    np.testing.assert_array_equal(focus_rs.load_policy(str(path)).predict(obs), policy.predict(obs))


def test_saved_file_is_tensors_and_plain_data_for_torch_weights_only(tmp_path):
    path = Policy.from_agent(_trained_agent()).save(tmp_path / "p.pt")
    state = torch.load(path, weights_only=True)  # no allow-listed globals needed
    assert state["format"] == "focus-rs/policy"
    assert all(isinstance(v, torch.Tensor) for v in state["actor"].values())
    for key, value in state.items():
        if key != "actor":
            assert isinstance(value, (str, int, float, list, type(None))), key


def test_loads_the_agent_state_dict_the_pipeline_writes(tmp_path):
    agent = _trained_agent()
    atomic_save(agent.state_dict(), tmp_path / "policy.pt")
    policy = load_policy(tmp_path)
    obs = _observations()
    np.testing.assert_array_equal(policy.predict(obs), agent.act(obs, deterministic=True))
    assert policy.env_id is None and policy.hidden_sizes == (32, 16)


class _RunsACommand:
    """Unpickling this calls os.system: what a crafted policy file does with a full unpickler."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_pickle_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "pwned"
    state = Policy.from_agent(_trained_agent()).to_state()
    state["metadata_json"] = _RunsACommand(marker)
    torch.save(state, tmp_path / "policy.pt")  # torch.save pickles the object
    with pytest.raises(PolicyFileError, match="refusing to unpickle"):
        load_policy(tmp_path)
    assert not marker.exists()


def test_clear_errors(tmp_path):
    with pytest.raises(PolicyFileError, match="does not exist"):
        load_policy(tmp_path / "nowhere")
    with pytest.raises(PolicyFileError, match="has no policy.pt"):
        load_policy(tmp_path)
    (tmp_path / "garbage.pt").write_bytes(b"not a torch file")
    with pytest.raises(PolicyFileError, match="corrupted"):
        Policy.load(tmp_path / "garbage.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(PolicyFileError, match="neither a focus-rs policy"):
        Policy.load(tmp_path / "other.pt")
    state = Policy.from_agent(_trained_agent()).to_state()
    torch.save({**state, "format_version": 99}, tmp_path / "future.pt")
    with pytest.raises(PolicyFileError, match="format_version 99"):
        Policy.load(tmp_path / "future.pt")
    torch.save({**state, "obs_dim": OBS_DIM + 1}, tmp_path / "mismatch.pt")
    with pytest.raises(PolicyFileError, match="do not fit obs_dim=6"):
        Policy.load(tmp_path / "mismatch.pt")
    policy = Policy.from_state(state)
    with pytest.raises(ValueError, match=r"obs must have shape \(5,\) or \(N, 5\)"):
        policy.predict(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        policy.predict(np.full(OBS_DIM, np.nan))
    with pytest.raises(TypeError, match="deterministic must be a bool"):
        policy.predict(np.zeros(OBS_DIM), deterministic="yes")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="metadata is not JSON-compatible"):
        Policy(3, 1, -1, 1, metadata={"f": object()})


def test_a_user_script_type_checks_with_mypy(tmp_path, run_mypy):
    """focus_rs.load_policy and Policy.predict have real types for mypy (the lazy names included)."""
    good = tmp_path / "good.py"
    good.write_text(
        textwrap.dedent("""
        import numpy as np
        import focus_rs

        policy = focus_rs.load_policy("runs/car")
        action: np.ndarray = policy.predict(np.zeros(policy.obs_dim), deterministic=True)
    """)
    )
    bad = tmp_path / "bad.py"
    bad.write_text(
        textwrap.dedent("""
        import focus_rs

        policy = focus_rs.load_policy("runs/car")
        policy.predict([0.0], determinstic=True)
        count: str = policy.obs_dim
    """)
    )
    result = run_mypy(good, bad)
    assert result.returncode == 1, result.stdout + result.stderr
    errors = [line for line in result.stdout.splitlines() if ": error:" in line]
    assert not [line for line in errors if line.startswith(good.name)], result.stdout
    assert any('Unexpected keyword argument "determinstic"' in line for line in errors), result.stdout
    assert any("Incompatible types in assignment" in line for line in errors), result.stdout


def test_torch_is_not_imported_by_import_focus_rs():
    code = "import sys, focus_rs; assert 'torch' not in sys.modules; assert 'load_policy' in dir(focus_rs)"
    subprocess.run([sys.executable, "-c", code], check=True)
