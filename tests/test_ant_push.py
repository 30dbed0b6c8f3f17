"""Ant Push (brax): the slot contract, deaths, the episode's end and the group reward.

brax compiles are slow (about a minute for a step on 2 cores), so every test
shares one environment and three compiled functions (reset, one step without the
auto-reset, and building a state from joint positions), and hand-built states
replace long rollouts.
"""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mapoca_jax import envs
from mapoca_jax.envs import ant_push

K = 3


def test_the_package_imports_no_brax_and_lists_the_task_as_optional():
    code = (
        "import sys, mapoca_jax, mapoca_jax.envs as envs; "
        "p = envs.default_params('ant_push'); "
        "assert 'ant_push' in envs.registry.optional_names() and 'ant_push' not in envs.names(); "
        "assert not any(m == 'brax' or m.startswith('brax.') for m in sys.modules), 'brax imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_without_brax_make_is_a_one_line_import_error(monkeypatch, tmp_path, capsys):
    for name in ("brax", "brax.io", "brax.io.mjcf"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(ImportError) as info:
        envs.make("ant_push")
    message = str(info.value)
    assert "\n" not in message and "pip install -e '.[brax]'" in message
    # and the command line says it in one line, exit 2, before writing anything
    from mapoca_jax.train import main

    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_info:
        main(["--env", "ant_push", "--out", str(out)])
    assert exit_info.value.code == 2 and not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -e '.[brax]'" in err[0], err


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="backend"):
        envs.make("ant_push", backend="spring")
    with pytest.raises(ValueError, match="num_agents"):
        envs.make("ant_push", num_agents=0)


@pytest.fixture(scope="module")
def world():
    pytest.importorskip("brax")
    env = envs.make("ant_push", max_steps=20)
    reset = jax.jit(env.reset)
    step = jax.jit(env.step_no_reset)

    @jax.jit
    def build(q, qd, alive):
        return ant_push.AntPushState(physics=env._init(q, qd), alive=alive, time=jnp.zeros((), jnp.int32))

    return env, reset, step, build


def _start_q(env, state):
    return np.array(state.physics.q), np.zeros_like(np.array(state.physics.qd))


def _flip(q, k):
    """Ant ``k`` upside down, torso 0.4 m up (where it stands it falls: it dies)."""
    base = k * ant_push.ANT_Q
    q[base + 2] = 0.4
    q[base + 3 : base + 7] = [0.0, 1.0, 0.0, 0.0]  # 180 degrees about x
    return q


def test_shapes_and_the_slot_contract(world):
    env, reset, step, _ = world
    assert env.num_agents == K and env.obs_dim == 32 + 5 * (K - 1)
    space = env.action_space
    assert not space.discrete and space.dim == 8
    state, ts = reset(jax.random.PRNGKey(0))
    assert ts.obs.shape == (K, env.obs_dim) and ts.action_mask.shape == (K, 1)
    assert bool(jnp.all(ts.active)) and bool(jnp.all(ts.action_mask[:, 0] == ts.active))
    key = jax.random.PRNGKey(1)
    p = env.params
    gap = (
        lambda st: np.maximum(  # each torso's horizontal gap to the box's faces
            np.linalg.norm(
                np.asarray(st.physics.x.pos[env._torso, :2]) - np.asarray(st.physics.x.pos[env._box, :2]),
                axis=-1,
            )
            - (p.box_half + ant_push.TORSO_RADIUS),
            0.0,
        )
    )
    for _ in range(5):  # random controls (out of range too: core clips them)
        key, k = jax.random.split(key)
        actions = jax.random.uniform(k, (K, 8), minval=-1.5, maxval=1.5)
        before = gap(state)
        state, ts = step(k, state, actions)
        assert np.all(np.isfinite(np.asarray(ts.obs))) and np.isfinite(float(ts.group_reward))
        np.testing.assert_array_equal(np.asarray(ts.action_mask[:, 0]), np.asarray(ts.active))
        # own reward: the approach to the box less the control cost of what was applied
        cost = p.ctrl_cost * np.sum(np.clip(np.asarray(actions), -1, 1) ** 2, axis=-1)
        expected = p.approach_scale * (before - gap(state)) - cost
        assert float(ts.info["deaths"]) == 0.0
        np.testing.assert_allclose(np.asarray(ts.reward), expected, rtol=1e-4, atol=1e-6)
    assert int(state.time) == 5
    frame = env.render(state)
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8


def test_a_dead_ant_leaves_its_slot_for_good_and_is_parked(world):
    env, reset, step, build = world
    state, _ = reset(jax.random.PRNGKey(2))
    q, qd = _start_q(env, state)
    state = build(_flip(q, 0), qd, jnp.ones((K,), bool))
    actions = jnp.zeros((K, 8))
    state, ts = step(jax.random.PRNGKey(0), state, actions)
    np.testing.assert_array_equal(np.asarray(ts.active), [False, True, True])
    assert float(ts.info["deaths"]) == 1.0 and not bool(ts.terminated)
    # its last reward is of where it fell, not of the parking spot 20 m away
    assert abs(float(ts.reward[0])) < 0.05
    assert np.all(np.asarray(ts.obs[0]) == 0.0) and not bool(ts.action_mask[0, 0])
    obs = np.asarray(ts.obs)  # its mates see zeros in its place (ant 1's second mate, ant 2's first)
    assert np.all(obs[1, 37:42] == 0.0) and np.all(obs[2, 32:37] == 0.0) and obs[1, 36] == 1.0
    assert float(state.physics.x.pos[env._torso[0], 0]) < -15.0  # parked far out of the arena
    for t in range(2):  # it stays dead, out of the way, unrewarded, whatever its slot sends
        state, ts = step(jax.random.PRNGKey(t), state, jnp.ones((K, 8)))
        assert not bool(ts.active[0]) and float(ts.reward[0]) == 0.0
    assert float(state.physics.x.pos[env._torso[0], 0]) < -15.0


def test_the_episode_terminates_when_every_ant_is_dead(world):
    env, reset, step, build = world
    state, _ = reset(jax.random.PRNGKey(3))
    q, qd = _start_q(env, state)
    for k in range(K):
        q = _flip(q, k)
    state = build(q, qd, jnp.ones((K,), bool))
    state, ts = step(jax.random.PRNGKey(0), state, jnp.zeros((K, 8)))
    assert bool(ts.terminated) and not bool(ts.truncated) and float(ts.info["success"]) == 0.0
    assert not bool(jnp.any(ts.active)) and float(ts.info["deaths"]) == K


def test_box_progress_is_the_group_reward_and_the_goal_ends_the_episode(world):
    env, reset, step, build = world
    p = env.params
    state, _ = reset(jax.random.PRNGKey(4))
    q, qd = _start_q(env, state)
    box = K * ant_push.ANT_Q
    box_qd = K * ant_push.ANT_QD
    q[box : box + 2] = [0.0, 0.0]
    qd[box_qd] = 2.0  # sliding towards the goal at (2.5, 0)
    state = build(q, qd, jnp.ones((K,), bool))
    before = float(jnp.linalg.norm(state.physics.x.pos[env._box, :2] - jnp.asarray(env.goal)))
    state, ts = step(jax.random.PRNGKey(0), state, jnp.zeros((K, 8)))
    after = float(ts.info["box_distance"])
    assert after < before - 0.02
    np.testing.assert_allclose(float(ts.group_reward), p.progress_scale * (before - after), rtol=1e-4)
    assert not bool(ts.terminated)
    # the box pushed to the goal's rim: success, the bonus, the end
    q[box : box + 2] = [p.goal_distance - p.goal_radius - 0.02, 0.0]
    state = build(q, qd, jnp.ones((K,), bool))
    state, ts = step(jax.random.PRNGKey(0), state, jnp.zeros((K, 8)))
    assert bool(ts.terminated) and float(ts.info["success"]) == 1.0
    assert float(ts.group_reward) > p.success_bonus
