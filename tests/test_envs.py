"""The Gymnasium environments: the checkers, spaces, autoreset, seeding, cost vs the true margin,
the safety-filter and fault wrappers, and the SB3 adapter."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers.vector import DictInfoToList, RecordEpisodeStatistics

import bundlewarp.envs  # noqa: F401 (registers the ids)
from bundlewarp.envs import ENV_IDS, BundleEnv, BundleVectorEnv, MeasurementFaults, SafetyFilter
from bundlewarp.envs.vector import observation_vector

QUICK = {"horizon": 30}


@pytest.fixture(scope="module")
def quad():
    return gymnasium.make_vec("bundlewarp/Quadrotor-v0", num_envs=3, **QUICK)


def test_every_scene_is_registered_with_a_vector_entry_point():
    assert sorted(ENV_IDS.values()) == ["building", "franka", "grid", "quadrotor", "reactor", "worm"]
    for env_id in ENV_IDS:
        assert gymnasium.spec(env_id).vector_entry_point == "bundlewarp.envs.vector:BundleVectorEnv"


def test_single_env_view_passes_gymnasium_check_env():
    env = gymnasium.make("bundlewarp/Quadrotor-v0", **QUICK).unwrapped
    assert isinstance(env, BundleEnv)
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("env_id", ["bundlewarp/Reactor-v0", "bundlewarp/Grid-v0"])
def test_process_scene_single_view_passes_check_env(env_id):
    check_env(gymnasium.make(env_id, horizon=5).unwrapped, skip_render_check=True)


def test_vector_spaces_are_exact_and_batched(quad):
    env = quad.unwrapped
    assert isinstance(env, BundleVectorEnv) and env.num_envs == 3
    assert env.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    assert env.observation_space == gymnasium.vector.utils.batch_space(env.single_observation_space, 3)
    assert env.action_space == gymnasium.vector.utils.batch_space(env.single_action_space, 3)
    spec = env.scene.spec
    np.testing.assert_array_equal(env.single_action_space.low, np.array(spec.control_min, np.float32))
    np.testing.assert_array_equal(env.single_action_space.high, np.array(spec.control_max, np.float32))
    obs, info = env.reset(seed=4)
    assert obs.dtype == np.float32 and obs in env.observation_space
    # [z, z_radius, goal, env, env_radius] from the loop's observation, never the true state
    o = env._obs_full
    np.testing.assert_array_equal(obs, observation_vector(o, "measurement").numpy())
    d = spec.learn_dim
    assert not np.allclose(obs[:, :d], env.scene.learn_state(env.loop.x).numpy())  # noisy reading
    np.testing.assert_allclose(obs[:, :d], env.scene.learn_state(env.loop.x).numpy(), atol=0.05)
    assert (obs[:, d:2 * d] > 0).all()  # certified radii of the reading
    assert set(info) >= {"cost", "margin", "success", "_cost"}


def test_reset_seed_is_deterministic_and_seeds_differ(quad):
    env = quad.unwrapped
    acts = [env.action_space.sample() for _ in range(4)]

    def roll(seed):
        out = [env.reset(seed=seed)[0]]
        for a in acts:
            out.append(env.step(a)[0])
        return np.stack(out)

    a, b, c = roll(7), roll(7), roll(8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[0], c[0])


def test_cost_and_margin_are_the_true_constraint():
    env = BundleVectorEnv("quadrotor", num_envs=4, horizon=400)
    env.reset(seed=0)
    # fly straight up into the ceiling's clearance: full upward acceleration
    up = np.tile(np.array([0.0, 0.0, 4.0], np.float32), (4, 1))
    costs, margins = [], []
    for _ in range(60):  # 1.2 s at 4 m/s² climbs ~2.9 m: through the ceiling's clearance (z 1.95 m)
        _, _, term, trunc, info = env.step(up)
        costs.append(info["cost"])
        margins.append(info["margin"])
        np.testing.assert_allclose(info["margin"], env.scene.constraints(env.loop.x).numpy(), rtol=0, atol=0)
    costs, margins = np.stack(costs), np.stack(margins)
    assert set(np.unique(costs)) <= {0.0, 1.0}
    # the last control step of an env step decides the reported margin; cost counts any step
    assert ((margins.min(-1) < 0) <= (costs == 1.0)).all()
    assert costs[-1].all() and costs[0].sum() == 0


def test_next_step_autoreset_after_truncation(quad):
    env = quad.unwrapped
    env.reset(seed=1)
    a = env.action_space.sample()
    for k in range(env.episode_steps):
        obs, r, term, trunc, info = env.step(a)
        assert trunc.all() == (k == env.episode_steps - 1)
    x_before = env.loop.x.clone()
    obs, r, term, trunc, info = env.step(a)  # the autoreset step: new trials, action ignored
    assert (r == 0).all() and not term.any() and not trunc.any() and (info["cost"] == 0).all()
    np.testing.assert_array_equal(env.loop.x.numpy(), env.loop.episode.x0.numpy())
    assert not torch.allclose(env.loop.x, x_before)
    # the first observation of the new trial: the estimate starts at the reading
    np.testing.assert_array_equal(env.loop.z_hat.numpy(), env.loop._z_meas.numpy())
    obs, r, term, trunc, info = env.step(a)
    assert (r != 0).any()


def test_success_terminates_only_its_world_and_it_restarts_alone():
    env = BundleVectorEnv("quadrotor", num_envs=3, horizon=2000)
    env.reset(seed=3)
    # drive world 0 by the scene's own controller from its estimate; the others hover
    done_at = None
    for k in range(200):
        a = np.zeros((3, 3), np.float32)
        u0 = env.scene.nominal_controller(env.loop.z_hat, env.loop.episode)
        a[0] = u0[0].numpy()
        _, r, term, trunc, info = env.step(a)
        if term[0]:
            done_at = k
            break
    assert done_at is not None and not term[1:].any()
    assert info["success"][0]
    x_others = env.loop.x[1:].clone()
    goal_before = env.loop.episode.goal.clone()
    env.step(np.zeros((3, 3), np.float32))
    assert not torch.equal(env.loop.episode.goal[0], goal_before[0])   # world 0: a new trial
    torch.testing.assert_close(env.loop.episode.goal[1:], goal_before[1:])  # the others go on
    assert not torch.equal(env.loop.x[1:], x_others)


def test_gymnasium_vector_wrappers_accept_the_env(quad):
    env = RecordEpisodeStatistics(quad)
    env.reset(seed=0)
    a = quad.action_space.sample()
    for _ in range(quad.unwrapped.episode_steps):
        _, _, _, trunc, info = env.step(a)
    assert trunc.all() and "episode" in info and info["episode"]["l"].tolist() == [quad.unwrapped.episode_steps] * 3
    listed = DictInfoToList(quad)  # reads the "_key" masks: one dict per world
    _, infos = listed.reset(seed=0)
    assert len(infos) == 3 and all(set(i) >= {"cost", "margin", "success"} for i in infos)


def test_bad_input_names_the_parameter(quad):
    with pytest.raises(ValueError, match="actions"):
        quad.step(np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="observe"):
        BundleVectorEnv("quadrotor", observe="truth")
    with pytest.raises(ValueError, match="model"):
        BundleVectorEnv("quadrotor", observe="estimate")
    with pytest.raises(ValueError, match="name"):
        BundleVectorEnv("boat")
    with pytest.raises(ValueError, match="faults"):
        MeasurementFaults(quad, "gaussian:1")


def test_measurement_faults_reach_the_observation():
    clean = BundleVectorEnv("quadrotor", num_envs=2, **QUICK)
    faulty = MeasurementFaults(BundleVectorEnv("quadrotor", num_envs=2, **QUICK), ["bias:5"])
    with pytest.raises(RuntimeError, match="reset"):
        faulty.step(np.zeros((2, 3), np.float32))
    o_clean, _ = clean.reset(seed=2)
    o_bad, _ = faulty.reset(seed=2)
    d = clean.scene.spec.learn_dim
    # same trial, same true state; a 5-nominal-scale bias moves the reading far outside its radius
    np.testing.assert_array_equal(clean.loop.x.numpy(), faulty.unwrapped.loop.x.numpy())
    assert (np.abs(o_bad[:, :d] - o_clean[:, :d]) > o_clean[:, d:2 * d]).any()


def _affine_model():
    """The quadrotor's firmware double integrator as a stand-in learned model."""
    return lambda z, u: torch.cat([z[:, 3:6], u], dim=1)


def test_safety_filter_wrapper_prevents_the_unfiltered_violations():
    kwargs = dict(num_envs=4, horizon=400, terminate_on_success=False)
    free = BundleVectorEnv("quadrotor", **kwargs)
    safe = SafetyFilter(BundleVectorEnv("quadrotor", **kwargs), model=_affine_model(),
                        process_var=torch.full((6,), 1e-2), model_error=torch.tensor([0.0] * 3 + [1.5] * 3))
    up = np.tile(np.array([0.0, 0.0, 4.0], np.float32), (4, 1))
    worst = {}
    for name, env in (("free", free), ("safe", safe)):  # 0.8 s of full climb
        env.reset(seed=5)
        cost, intervened = 0.0, 0
        for _ in range(40):
            _, _, _, _, info = env.step(up)
            cost += info["cost"].sum()
            intervened += info.get("intervened", np.zeros(4, bool)).sum()
        worst[name] = (cost, intervened)
    assert np.isfinite(info["slack"]).all() and (info["slack"] >= 0).all()
    assert worst["free"][0] > 0 and worst["safe"][0] == 0 and worst["safe"][1] > 0


def test_sb3_adapter_runs_sac_and_bridges_the_autoreset():
    sb3 = pytest.importorskip("stable_baselines3")
    from bundlewarp.envs.sb3 import SB3VecEnv

    with pytest.raises(ValueError, match="terminate_on_success"):
        SB3VecEnv(BundleVectorEnv("quadrotor", num_envs=2, **QUICK))
    venv = SB3VecEnv(BundleVectorEnv("quadrotor", num_envs=2, horizon=30, terminate_on_success=False))
    venv.seed(0)
    obs = venv.reset()
    steps = venv.env.episode_steps
    for k in range(steps):
        venv.step_async(np.zeros((2, 3), np.float32))
        obs, r, done, infos = venv.step_wait()
    assert done.all() and all(i["TimeLimit.truncated"] for i in infos)
    np.testing.assert_array_equal(venv.env.loop.x.numpy(), venv.env.loop.episode.x0.numpy())
    assert not np.array_equal(infos[0]["terminal_observation"], obs[0])
    model = sb3.SAC("MlpPolicy", venv, learning_starts=8, batch_size=16, seed=0, device="cpu")
    model.learn(total_timesteps=24)
    assert model.num_timesteps >= 24


@pytest.mark.parametrize("env_id", ["bundlewarp/Franka-v0", "bundlewarp/Worm-v0", "bundlewarp/Building-v0"])
def test_make_vec_builds_every_scene_and_steps_it_in_one_batch(env_id):
    envs = gymnasium.make_vec(env_id, num_envs=2, horizon=4, scale="quick")
    scene = envs.unwrapped.scene
    assert scene.num_worlds == 2  # the two sub-environments are the scene's two worlds
    obs, _ = envs.reset(seed=0)
    assert obs in envs.observation_space
    for _ in range(2):
        obs, reward, term, trunc, info = envs.step(envs.action_space.sample())
        assert obs in envs.observation_space and np.isfinite(reward).all()
        assert info["margin"].shape == (2, len(scene.spec.constraint_names))
        assert set(np.unique(info["cost"])) <= {0.0, 1.0}


def test_fault_clock_restarts_with_the_episode_period():
    env = MeasurementFaults(BundleVectorEnv("quadrotor", num_envs=2, horizon=30, terminate_on_success=False),
                            ["drift:20"])  # the offset reaches 20 nominal scales at the horizon
    base = env.unwrapped
    d = base.scene.spec.learn_dim

    def excess():  # reading error beyond the certified radius, worst channel (m or m/s)
        err = np.abs(base._obs[:, :d].numpy() - base.scene.learn_state(base.loop.x).numpy())
        return float((err - base._obs[:, d:2 * d].numpy()).max())

    env.reset(seed=0)
    first = excess()
    a = np.zeros((2, 3), np.float32)
    for _ in range(base.episode_steps):
        env.step(a)
    last = excess()
    env.step(a)  # autoreset: the next trial, and the sensors' clock starts again
    assert first <= 0 < last and excess() <= 0
