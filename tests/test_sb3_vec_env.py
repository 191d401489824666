"""The Stable-Baselines3 VecEnv adapter (skipped when SB3 / sb3-contrib are not installed)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from stable_baselines3.common.vec_env import VecMonitor, VecNormalize  # noqa: E402

import tunnel_marl  # noqa: E402
from tunnel_marl import parallel_env  # noqa: E402
from tunnel_marl.envs.sb3_vec_env import TunnelVecEnv  # noqa: E402
from tunnel_marl.envs.shared import observation_bounds  # noqa: E402
from tunnel_marl.model.spaces import OBS, OBS_DIM, Action, Mode  # noqa: E402

SHORT = {"trial_duration": 600.0}


def random_legal(rng: np.random.Generator, mask: np.ndarray) -> np.ndarray:
    """A random action per slot: YIELD only where the mask allows it."""
    return np.where(mask[:, Action.YIELD], rng.integers(0, 2, mask.shape[0]), Action.GO).astype(np.int64)


def rollout(env: TunnelVecEnv, seed: int, action_seed: int, steps: int) -> list[tuple]:
    env.seed(seed)
    obs = env.reset()
    rng = np.random.default_rng(action_seed)
    out = [obs]
    for _ in range(steps):
        obs, rew, done, infos = env.step(random_legal(rng, env.action_masks()))
        out.append((obs, rew, done))
    return out


@pytest.mark.parametrize("n_robots", [1, 3, 7])
def test_shapes_and_spaces(n_robots):
    env = tunnel_marl.vec_env(num_envs=4, n_robots=n_robots, **SHORT)
    assert isinstance(env, TunnelVecEnv)
    assert env.num_envs == 4 * n_robots
    low, high = observation_bounds()
    assert env.observation_space.shape == (OBS_DIM,) and env.observation_space.dtype == np.float32
    np.testing.assert_array_equal(env.observation_space.low, low)
    np.testing.assert_array_equal(env.observation_space.high, high)
    assert env.action_space.n == 2
    env.seed(0)
    obs = env.reset()
    assert obs.shape == (4 * n_robots, OBS_DIM) and obs.dtype == np.float32
    assert env.action_masks().shape == (4 * n_robots, 2) and env.action_masks().dtype == bool
    rng = np.random.default_rng(0)
    for _ in range(20):
        obs, rew, done, infos = env.step(random_legal(rng, env.action_masks()))
        assert obs.shape == (4 * n_robots, OBS_DIM) and obs.dtype == np.float32
        assert rew.shape == (4 * n_robots,) and rew.dtype == np.float32
        assert done.shape == (4 * n_robots,) and done.dtype == bool
        assert len(infos) == 4 * n_robots
        assert all(env.observation_space.contains(o) for o in obs)
    assert env.get_attr("render_mode") == [None] * env.num_envs
    assert env.env_is_wrapped(VecMonitor) == [False] * env.num_envs


def test_team_reward_shared_within_tunnel_and_individual_sums_to_it():
    team = tunnel_marl.vec_env(num_envs=3, **SHORT)
    ind = tunnel_marl.vec_env(num_envs=3, reward="individual", **SHORT)
    total_team = total_ind = 0.0
    for env in (team, ind):
        env.seed(5)
        env.reset()
    rng = np.random.default_rng(1)
    for _ in range(150):
        a = random_legal(rng, team.action_masks())
        np.testing.assert_array_equal(team.action_masks(), ind.action_masks())
        _, rt, _, _ = team.step(a)
        _, ri, _, _ = ind.step(a)
        rt3, ri3 = rt.reshape(3, 3), ri.reshape(3, 3)
        assert (rt3 == rt3[:, :1]).all()  # every robot of a tunnel gets the same team reward
        np.testing.assert_allclose(ri3.sum(axis=1), rt3[:, 0], rtol=1e-5)
        total_team += rt.sum()
        total_ind += ri.sum()
    assert total_team > 0 and total_ind > 0


def test_masks_agree_with_decision_field():
    env = tunnel_marl.vec_env(num_envs=5, **SHORT)
    env.seed(2)
    obs = env.reset()
    rng = np.random.default_rng(2)
    seen_no_decision = False
    for _ in range(100):
        mask = env.action_masks()
        pending = obs[:, OBS["decision"]].any(axis=1)
        assert mask[:, Action.GO].all()
        np.testing.assert_array_equal(mask[:, Action.YIELD], pending)
        assert env.env_method("action_masks")[3].tolist() == mask[3].tolist()
        seen_no_decision |= not pending.all()
        obs, _, _, _ = env.step(random_legal(rng, mask))
    assert seen_no_decision
    # every step stops at a decision in every tunnel that has not just been reset
    assert pending.reshape(5, 3).any(axis=1).all()


def test_auto_reset_sets_terminal_observation_and_truncation():
    B, N = 3, 3
    env = tunnel_marl.vec_env(num_envs=B, n_robots=N, **SHORT)
    env.seed(0)
    obs = env.reset()
    fresh = obs[:N].copy()
    rng = np.random.default_rng(0)
    done_seen = 0
    for _ in range(2000):
        prev_time = obs[:, OBS["time"].start].copy()
        obs, rew, done, infos = env.step(random_legal(rng, env.action_masks()))
        d3 = done.reshape(B, N)
        assert (d3 == d3[:, :1]).all()  # a tunnel's robots end together
        for slot in range(B * N):
            if done[slot]:
                term = infos[slot]["terminal_observation"]
                assert infos[slot]["TimeLimit.truncated"] is True
                assert term.shape == (OBS_DIM,) and term[OBS["time"].start] == 1.0
                assert term[OBS["time"].start] >= prev_time[slot]
                np.testing.assert_array_equal(obs[slot], fresh[slot % N])  # fresh reset obs
                assert obs[slot, OBS["mode"].start + Mode.HOME] == 1.0
            else:
                assert "terminal_observation" not in infos[slot] and "TimeLimit.truncated" not in infos[slot]
        if done.any():
            done_seen += 1
            assert env.core_state.t[d3[:, 0]].max() == 0.0
            assert (env.core_state.t[~d3[:, 0]] > 0).all()
            np.testing.assert_array_equal(env.action_masks()[done], np.ones((done.sum(), 2), bool))
        if done_seen >= 3:
            break
    assert done_seen >= 3


def test_seed_reproducible_and_different_seed_differs():
    env = tunnel_marl.vec_env(num_envs=4, **SHORT)
    a = rollout(env, seed=3, action_seed=0, steps=80)
    b = rollout(env, seed=3, action_seed=0, steps=80)
    c = rollout(env, seed=4, action_seed=0, steps=80)
    np.testing.assert_array_equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:], strict=True):
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)
    assert any(not np.array_equal(x[0], y[0]) for x, y in zip(a[1:], c[1:], strict=True))


def test_reset_without_seed_continues_generator():
    env = tunnel_marl.vec_env(num_envs=2, **SHORT)
    a = rollout(env, seed=7, action_seed=0, steps=50)
    env.reset()  # no seed stored: continues the generator, so a different trajectory
    rng = np.random.default_rng(0)
    obs = [env.step(random_legal(rng, env.action_masks()))[0] for _ in range(50)]
    assert any(not np.array_equal(x[0], o) for x, o in zip(a[1:], obs, strict=True))


def test_matches_pettingzoo_env_over_a_full_trial():
    params = dict(n_robots=3, **SHORT)
    pz = parallel_env(**params)
    vec = tunnel_marl.vec_env(num_envs=1, **params)
    agents = pz.possible_agents
    pz_obs, _ = pz.reset(seed=11)
    vec.seed(11)
    v_obs = vec.reset()
    np.testing.assert_array_equal(v_obs, np.stack([pz_obs[a]["observation"] for a in agents]))
    rng = np.random.default_rng(11)
    steps = 0
    total = 0.0
    while True:
        mask = np.stack([pz_obs[a]["action_mask"] for a in agents]).astype(bool)
        np.testing.assert_array_equal(vec.action_masks(), mask)
        act = random_legal(rng, mask)
        pz_obs, pz_rew, _, pz_trunc, _ = pz.step({a: int(act[i]) for i, a in enumerate(agents)})
        v_obs, v_rew, v_done, v_infos = vec.step(act)
        steps += 1
        expected_obs = np.stack([pz_obs[a]["observation"] for a in agents])
        np.testing.assert_array_equal(v_rew, np.array([pz_rew[a] for a in agents], np.float32))
        total += float(v_rew[0])
        assert v_done.tolist() == [pz_trunc[a] for a in agents]
        if v_done.all():
            terminal = np.stack([info["terminal_observation"] for info in v_infos])
            np.testing.assert_array_equal(terminal, expected_obs)
            break
        np.testing.assert_array_equal(v_obs, expected_obs)
        assert steps < 10_000
    assert steps > 10 and total > 0
    np.testing.assert_allclose(total, pz.core_state.mass[0], rtol=1e-5)


def test_works_under_vec_monitor_and_vec_normalize():
    env = VecNormalize(VecMonitor(tunnel_marl.vec_env(num_envs=2, **SHORT)), norm_obs=True, norm_reward=True)
    env.seed(0)
    obs = env.reset()
    assert obs.shape == (6, OBS_DIM)
    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(300):
        masks = env.env_method("action_masks")
        obs, rew, done, infos = env.step(random_legal(rng, np.stack(masks)))
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        episodes += [info["episode"] for info in infos if "episode" in info]
        for info, d in zip(infos, done, strict=True):
            if d:
                assert info["TimeLimit.truncated"] and info["terminal_observation"].shape == (OBS_DIM,)
    assert len(episodes) >= 6  # at least one trial of every slot ended
    assert all(ep["r"] >= 0 and ep["l"] > 0 for ep in episodes)
    assert env.get_attr("render_mode") == [None] * 6


def test_maskable_ppo_learns_end_to_end():
    from sb3_contrib import MaskablePPO

    env = tunnel_marl.vec_env(num_envs=2, **SHORT)
    model = MaskablePPO("MlpPolicy", env, n_steps=16, batch_size=32, n_epochs=1, seed=0, verbose=0,
                        policy_kwargs={"net_arch": [16]})
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    obs = env.reset()
    actions, _ = model.predict(obs, action_masks=env.action_masks(), deterministic=True)
    assert actions.shape == (6,)
    assert (actions[~env.action_masks()[:, Action.YIELD]] == Action.GO).all()


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="num_envs"):
        tunnel_marl.vec_env(num_envs=0)
    with pytest.raises(ValueError, match="num_envs"):
        tunnel_marl.vec_env(num_envs=2.5)
    with pytest.raises(ValueError, match="no_such_param"):
        tunnel_marl.vec_env(num_envs=1, no_such_param=3)
    with pytest.raises(ValueError, match="reward"):
        tunnel_marl.vec_env(num_envs=1, reward="selfish")
    env = tunnel_marl.vec_env(num_envs=2, **SHORT)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5, np.int64))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3), np.int64))
    with pytest.raises(ValueError, match="0 \\(GO\\) or 1 \\(YIELD\\)"):
        env.step(np.full(6, 2, np.int64))
    with pytest.raises(ValueError, match="0 \\(GO\\) or 1 \\(YIELD\\)"):
        env.step(np.full(6, -1, np.int64))
    with pytest.raises(ValueError, match="integers"):
        env.step(np.full(6, 0.5))
    with pytest.raises(ValueError, match="subset"):
        env.set_attr("reward_mode", "individual", indices=[0])


def test_float_and_string_actions_are_refused_as_by_the_parallel_env():
    env = tunnel_marl.vec_env(num_envs=2, **SHORT)
    env.reset()
    for bad in (np.zeros(6), np.ones(6, np.float32), np.array(["0"] * 6), np.zeros(6, bool),
                np.array([0] * 6, object)):
        with pytest.raises(ValueError, match=rf"actions must be integers 0 \(GO\) or 1 \(YIELD\), "
                                             rf"got an array of dtype {bad.dtype}"):
            env.step(bad)
    env.step(np.zeros(6, np.int32))   # any integer dtype is fine


@pytest.mark.parametrize("seed", [-1, 1.5, "abc", True])
def test_seed_refuses_a_bad_seed_at_once(seed):
    env = tunnel_marl.vec_env(num_envs=2, **SHORT)
    with pytest.raises(ValueError, match="seed must be (None or )?a non-negative integer"):
        env.seed(seed)


def test_set_attr_reward_mode_is_checked():
    env = tunnel_marl.vec_env(num_envs=2, **SHORT)
    with pytest.raises(ValueError, match=r"reward must be one of team, individual, got 'bogus'"):
        env.set_attr("reward_mode", "bogus")
    assert env.get_attr("reward_mode") == ["team"] * 6
    env.set_attr("reward_mode", "individual")
    assert env.get_attr("reward_mode") == ["individual"] * 6


def test_import_tunnel_marl_does_not_import_sb3_or_torch():
    code = ("import sys, tunnel_marl; tunnel_marl.parallel_env(); "
            "print(any(m in sys.modules for m in "
            "('torch', 'stable_baselines3', 'tunnel_marl.envs.sb3_vec_env')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
