"""The PettingZoo adapter and rendering, through their public API only."""

from __future__ import annotations

import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

from tunnel_marl import env as aec_env
from tunnel_marl import parallel_env
from tunnel_marl.envs.render import MODE_LETTERS, render_ansi, render_rgb
from tunnel_marl.model import core
from tunnel_marl.model.core import GLOBAL_PER_TUNNEL
from tunnel_marl.model.params import make_params
from tunnel_marl.model.spaces import OBS, Action, Decision, Mode

WAIT_S = 600
"""s a subprocess of a test may take: about 10 s alone, generous for a busy 2-core machine."""

SHORT = {"trial_duration": 1800.0}
MASS_KG = GLOBAL_PER_TUNNEL.index("mass_kg")


def masked_actions(rng: np.random.Generator, env, obs) -> dict[str, int]:
    """A random legal action per live agent: YIELD only where the mask allows it."""
    return {agent: int(rng.integers(2)) if obs[agent]["action_mask"][Action.YIELD] else int(Action.GO)
            for agent in env.agents}


def rollout(env, seed: int | None, action_seed: int, max_steps: int) -> list[tuple]:
    """Reset (with ``seed``) and play seeded random legal actions until done or ``max_steps``."""
    rng = np.random.default_rng(action_seed)
    obs, infos = env.reset(seed=seed)
    records = [("reset", obs, infos)]
    for _ in range(max_steps):
        if not env.agents:
            break
        actions = masked_actions(rng, env, obs)
        obs, rew, term, trunc, infos = env.step(actions)
        records.append((actions, obs, rew, term, trunc, infos, env.state()))
    return records


def assert_same(a, b) -> None:
    """Deep equality of nested dicts/tuples/lists of arrays and scalars."""
    assert type(a) is type(b)
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    else:
        assert a == b


def observations_of(records) -> list[np.ndarray]:
    return [np.stack([o["observation"] for o in r[1].values()]) for r in records]


def trajectories_differ(a, b) -> bool:
    """True if the observations of two equally long rollouts differ at some step."""
    return any(not np.array_equal(x, y) for x, y in zip(observations_of(a), observations_of(b), strict=True))


# ---------------------------------------------------------------------------
# PettingZoo's own checkers
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("event_driven", [True, False])
def test_parallel_api(event_driven: bool) -> None:
    env = parallel_env(event_driven=event_driven, **SHORT)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(env, num_cycles=1000)
    assert [str(w.message) for w in caught] == []
    # the last episode ended (by time, or by max_cycles = 1000 per tick), so truncation was exercised
    assert env.agents == []


def test_aec_api() -> None:
    env = aec_env(**SHORT)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        api_test(env, num_cycles=1000)
    assert [str(w.message) for w in caught] == []


# ---------------------------------------------------------------------------
# determinism
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("event_driven, steps", [(False, 600), (True, 10_000)])
def test_same_seed_same_trajectory(event_driven: bool, steps: int) -> None:
    # event-driven: a 6 h trial gives several hundred decision steps
    kw = {"trial_duration": 21600.0} if event_driven else SHORT
    a = rollout(parallel_env(event_driven=event_driven, **kw), seed=11, action_seed=5, max_steps=steps)
    b = rollout(parallel_env(event_driven=event_driven, **kw), seed=11, action_seed=5, max_steps=steps)
    assert len(a) > 500
    if event_driven:
        assert all(a[-1][4].values()), "event-driven rollout should run to the end of the trial"
    else:
        assert len(a) == steps + 1
    assert_same(a, b)
    c = rollout(parallel_env(event_driven=event_driven, **kw), seed=12, action_seed=5, max_steps=steps)
    n = min(len(a), len(c))
    assert trajectories_differ(a[:n], c[:n])


def test_reset_seed_reproduces_and_unseeded_reset_continues() -> None:
    env = parallel_env(event_driven=False, **SHORT)
    first = rollout(env, seed=3, action_seed=1, max_steps=500)
    again = rollout(env, seed=3, action_seed=1, max_steps=500)
    assert_same(first, again)
    continued = rollout(env, seed=None, action_seed=1, max_steps=500)
    assert trajectories_differ(first, continued)
    # a reset without a seed continues the generator: a second env repeats the same sequence
    other = parallel_env(event_driven=False, **SHORT)
    rollout(other, seed=3, action_seed=1, max_steps=500)
    assert_same(continued, rollout(other, seed=None, action_seed=1, max_steps=500))


# ---------------------------------------------------------------------------
# spaces, masks, infos
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("event_driven, steps", [(False, 1200), (True, 10_000)])
def test_observations_in_space_and_mask_matches_decision(event_driven: bool, steps: int) -> None:
    # a 3 BL tunnel from the start, so that robots meet and contact decisions arise
    env = parallel_env(event_driven=event_driven, trial_duration=1200.0, initial_length=3.0)
    records = rollout(env, seed=0, action_seed=0, max_steps=steps)
    assert all(records[-1][4].values())  # the trial ended
    saw_contact_decision, total_ticks, max_ticks = False, 0, 0
    for rec in records:
        obs, infos = (rec[1], rec[2]) if rec[0] == "reset" else (rec[1], rec[5])
        for agent, o in obs.items():
            space = env.observation_space(agent)
            assert space.contains(o), (agent, o)
            pending = bool(o["observation"][OBS["decision"]].any())
            assert o["action_mask"].tolist() == [1, 1 if pending else 0]
            assert pending == (infos[agent]["decision"] != Decision.NONE)
            saw_contact_decision |= infos[agent]["decision"] == Decision.CONTACT
        if rec[0] != "reset":
            assert env.state_space.contains(rec[-1])
            any_pending = any(o["action_mask"][1] for o in obs.values())
            ticks = next(iter(infos.values()))["ticks"]
            total_ticks, max_ticks = total_ticks + ticks, max(max_ticks, ticks)
            elapsed = pytest.approx(total_ticks * env.params.dt)
            assert all(info["time_s"] == elapsed for info in infos.values())
            if event_driven:
                assert ticks >= 1
                # every step but the last stops because some robot must decide
                assert any_pending or all(rec[4].values())
            else:
                assert ticks == 1
    assert saw_contact_decision
    assert total_ticks == env.params.max_ticks
    assert (max_ticks > 1) == event_driven


def test_spaces_are_cached_and_shaped() -> None:
    env = parallel_env(n_robots=3)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"]
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert env.action_space(agent).n == 2
    obs, _ = env.reset(seed=0)
    assert env.state().shape == env.state_space.shape
    assert all(o["observation"].dtype == np.float32 and o["action_mask"].dtype == np.int8
               for o in obs.values())


def test_env_name_carries_the_environment_version() -> None:
    """PettingZoo's habit: the name ends in the version, which grows whenever a seed's results change;
    docs/history.md has a section on every version up to the current one."""
    from tunnel_marl._version import ENV_NAME, ENV_VERSION

    assert ENV_VERSION == 4 and ENV_NAME == "tunnel_marl_v4"
    for make in (parallel_env, aec_env):
        assert make(**SHORT).metadata["name"] == ENV_NAME
    history = (Path(__file__).resolve().parents[1] / "docs" / "history.md").read_text(encoding="utf-8")
    for version in range(ENV_VERSION + 1):
        assert f"### tunnel_marl_v{version}" in history, version
    assert ENV_NAME in (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")


def test_results_of_another_environment_version_are_refused_in_one_line() -> None:
    from tunnel_marl._version import ENV_VERSION, require_env_version

    require_env_version(ENV_VERSION, "a run trained", "use another --out")
    require_env_version(None, "a run trained", "use another --out", unrecorded_ok=True)
    for made, ok in ((ENV_VERSION - 1, False), (None, False), (ENV_VERSION - 1, True)):
        with pytest.raises(ValueError) as err:
            require_env_version(made, "a run trained", "use another --out", unrecorded_ok=ok)
        assert str(err.value) == (f"a run trained on tunnel_marl_v{made}, not on the installed "
                                  f"tunnel_marl_v{ENV_VERSION}: use another --out")


def test_per_tick_time_advances_by_dt() -> None:
    env = parallel_env(event_driven=False, dt=0.5, **SHORT)
    env.reset(seed=0)
    for k in range(1, 11):
        _, _, _, _, infos = env.step({})
        assert infos["robot_0"]["time_s"] == pytest.approx(0.5 * k)


def test_missing_agents_play_go() -> None:
    a, b = parallel_env(**SHORT), parallel_env(**SHORT)
    oa, _ = a.reset(seed=4)
    ob, _ = b.reset(seed=4)
    for _ in range(20):
        oa, *_ = a.step({})
        ob, *_ = b.step({agent: Action.GO for agent in b.agents})
        assert_same(oa, ob)


def test_max_cycles_truncates_and_is_read_at_step_time() -> None:
    env = parallel_env(event_driven=False, max_cycles=5, **SHORT)
    env.reset(seed=0)
    for _ in range(4):
        _, _, term, trunc, _ = env.step({})
        assert not any(trunc.values()) and not any(term.values())
    _, _, term, trunc, _ = env.step({})
    assert all(trunc.values()) and not any(term.values()) and env.agents == []
    env.max_cycles = 2
    env.reset(seed=0)
    env.step({})
    _, _, _, trunc, _ = env.step({})
    assert all(trunc.values()) and env.agents == []


# ---------------------------------------------------------------------------
# the package-level entry points
# ---------------------------------------------------------------------------
def test_package_env_stays_callable_in_a_fresh_interpreter() -> None:
    """``tunnel_marl.env`` keeps working after ``parallel_env()`` and after a first call."""
    code = ("import tunnel_marl\n"
            "tunnel_marl.parallel_env()\n"
            "for _ in range(2):\n"
            "    e = tunnel_marl.env(trial_duration=60.0)\n"
            "    e.reset(seed=0)\n"
            "print(type(e).__name__, len(e.possible_agents))\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=WAIT_S)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["OrderEnforcingWrapper", "3"]


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("value", [2, -1, 0.5, "1", None, True])
def test_invalid_action_value(value) -> None:
    env = parallel_env(**SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"invalid action {re.escape(repr(value))} for agent robot_1"):
        env.step({"robot_0": 0, "robot_1": value})


def test_unknown_agent_in_step() -> None:
    env = parallel_env(**SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"unknown agent 'robot_9'; allowed: robot_0, robot_1, robot_2"):
        env.step({"robot_9": 0})


@pytest.mark.parametrize("kwargs, pattern", [
    ({"speed": 0.1}, r"unknown argument\(s\) speed; allowed: env options .*event_driven.* n_robots"),
    ({"n_robots": 0}, r"n_robots must be in \[1, 1000\], got 0"),
    ({"grab_success": 1.5}, r"grab_success must be in \(0, 1\], got 1.5"),
    ({"render_mode": "human"}, r"render_mode must be None or one of ansi, rgb_array, got 'human'"),
    ({"reward": "selfish"}, r"reward must be one of team, individual, got 'selfish'"),
    ({"max_cycles": 0}, r"max_cycles must be None or an integer >= 1, got 0"),
])
def test_bad_constructor_arguments(kwargs, pattern) -> None:
    for make in (parallel_env, aec_env):
        with pytest.raises(ValueError, match=pattern) as err:
            make(**kwargs)
        assert "\n" not in str(err.value)


def test_unknown_agent_space() -> None:
    env = parallel_env()
    for get in (env.observation_space, env.action_space):
        with pytest.raises(ValueError, match=r"unknown agent 'robot_99'; allowed: robot_0, robot_1, robot_2"):
            get("robot_99")


def test_step_before_reset_and_after_end() -> None:
    env = parallel_env(event_driven=False, max_cycles=1, **SHORT)
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    env.step({})
    with pytest.raises(RuntimeError, match="episode is over"):
        env.step({})


@pytest.mark.parametrize("value", [2, -1, 0.5, "1", True])
def test_aec_rejects_a_bad_action_at_once_with_a_value_error(value) -> None:
    env = aec_env(**SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=rf"invalid action {re.escape(repr(value))} for agent robot_0; "
                                         r"allowed: 0 \(GO\), 1 \(YIELD\)"):
        env.step(value)
    env.step(0)   # still usable: the bad action changed nothing
    assert env.agent_selection == "robot_1"


def test_aec_observe_unknown_agent_is_a_value_error() -> None:
    env = aec_env(**SHORT)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"unknown agent 'robot_7'; allowed: robot_0, robot_1, robot_2"):
        env.observe("robot_7")
    assert env.observe("robot_2")["observation"].shape == (24,)


@pytest.mark.parametrize("seed", [-1, 1.5, "abc", True, 2**64])
def test_reset_refuses_a_bad_seed(seed) -> None:
    for make in (parallel_env, aec_env):
        env = make(**SHORT)
        with pytest.raises(ValueError, match="seed must be"):
            env.reset(seed=seed)
    assert parallel_env(**SHORT).reset(seed=np.int64(3))[0]["robot_0"]["observation"].shape == (24,)


# ---------------------------------------------------------------------------
# rewards
# ---------------------------------------------------------------------------
def test_team_reward_is_sum_of_individual_and_final_mass() -> None:
    team_env = parallel_env(reward="team", trial_duration=3600.0)
    ind_env = parallel_env(reward="individual", trial_duration=3600.0)
    team = rollout(team_env, seed=21, action_seed=2, max_steps=10_000)
    ind = rollout(ind_env, seed=21, action_seed=2, max_steps=10_000)
    assert len(team) == len(ind) and all(team[-1][4].values())
    team_total, ind_total, differs = 0.0, 0.0, False
    for t, i in zip(team[1:], ind[1:], strict=True):
        assert_same(t[1], i[1])  # the reward mode does not change the dynamics
        r_team, r_ind = t[2], i[2]
        assert len(set(r_team.values())) == 1 and all(isinstance(r, float) for r in r_team.values())
        assert sum(r_ind.values()) == pytest.approx(r_team["robot_0"], abs=1e-9)
        differs |= any(r != r_team["robot_0"] for r in r_ind.values())
        team_total += r_team["robot_0"]
        ind_total += sum(r_ind.values())
    assert team_total > 100.0  # the robots did dig
    assert differs  # some step rewarded one robot and not the others
    assert ind_total == pytest.approx(team_total)
    assert team_total == pytest.approx(float(team_env.state()[MASS_KG]) * 1000.0, rel=1e-5)
    assert team_total == pytest.approx(float(team_env.core_state.mass[0]), rel=1e-12)
    per_robot = {agent: sum(rec[2][agent] for rec in ind[1:]) for agent in ind_env.possible_agents}
    assert list(per_robot.values()) == pytest.approx(ind_env.core_state.deposited[0].tolist())


# ---------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------
def test_render_ansi_shows_every_robot() -> None:
    env = parallel_env(render_mode="ansi", n_robots=3, **SHORT)
    obs, _ = env.reset(seed=1)
    for _ in range(15):
        obs, *_ = env.step({})
        text = env.render()
        assert isinstance(text, str) and text
        for i, agent in enumerate(env.possible_agents):
            mode = Mode(int(np.argmax(obs[agent]["observation"][OBS["mode"]])))
            assert f"{MODE_LETTERS[mode]}{i}" in text
    assert "face" in text and "t=" in text


def test_render_rgb_array_changes_when_robots_move() -> None:
    env = parallel_env(render_mode="rgb_array", event_driven=False, **SHORT)
    env.reset(seed=1)
    first = env.render()
    assert isinstance(first, np.ndarray) and first.dtype == np.uint8
    assert first.ndim == 3 and first.shape[2] == 3
    assert len(np.unique(first.reshape(-1, 3), axis=0)) > 4  # walls, soil, tunnel, robots, ...
    frames = [first]
    for _ in range(40):
        env.step({})  # everyone enters, one robot at a time, and travels in
        frames.append(env.render())
    assert all(f.shape == first.shape for f in frames)
    changed = [not np.array_equal(a, b) for a, b in zip(frames[:-1], frames[1:], strict=True)]
    assert sum(changed) >= 10


def test_render_functions_draw_one_row_of_a_batch() -> None:
    params = make_params(n_robots=3, trial_duration=1800.0)
    batch = core.init_state(params, num_envs=3)
    for _ in range(300):
        core.tick(params, batch, np.zeros((3, 3), np.int64))
    images = [render_rgb(params, batch, r) for r in range(3)]
    for r in range(3):
        alone = batch.rows(r)
        assert np.array_equal(images[r], render_rgb(params, alone, 0))
        assert render_ansi(params, batch, r) == render_ansi(params, alone, 0)
    assert any(not np.array_equal(images[0], im) for im in images[1:])


def test_render_without_mode_returns_none() -> None:
    env = parallel_env(**SHORT)
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert env.render() is None


# ---------------------------------------------------------------------------
# sizes
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("n_robots", [1, 3, 7])
@pytest.mark.parametrize("event_driven", [True, False])
def test_robot_counts(n_robots: int, event_driven: bool) -> None:
    env = parallel_env(n_robots=n_robots, event_driven=event_driven, render_mode="ansi", **SHORT)
    records = rollout(env, seed=n_robots, action_seed=0, max_steps=400)
    if event_driven:
        assert all(records[-1][4].values())  # ran to the end of the trial
    else:
        assert len(records) == 401
    assert env.possible_agents == [f"robot_{i}" for i in range(n_robots)]
    for rec in records[1:]:
        assert set(rec[1]) == set(env.possible_agents)
        assert rec[-1].shape == env.state_space.shape and env.state_space.contains(rec[-1])
    assert isinstance(env.render(), str)
    last_obs = records[-1][1]
    trips = [o["observation"][OBS["trips"]][0] for o in last_obs.values()]
    assert sum(trips) > 0  # the robots did go into the tunnel
