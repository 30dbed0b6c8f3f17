"""MA-POCA's pieces: returns, the attention critic's invariances, the losses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mapoca_jax import networks
from mapoca_jax.algos import common
from mapoca_jax.networks import (
    LEAVE_ONE_OUT_FROM,
    POCACritic,
    ResidualSelfAttention,
    counterfactual_sets,
    masked_mean,
)


def _python_lambda_returns(r, v, term, done, gamma, lam):
    T = len(r)
    G = np.zeros(T)
    for t in reversed(range(T)):
        if done[t]:
            bracket = 0.0 if term[t] else v[t]
        elif t == T - 1:
            bracket = v[t]
        else:
            bracket = (1 - lam) * v[t] + lam * G[t + 1]
        G[t] = r[t] + gamma * bracket
    return G


def test_lambda_returns_match_a_python_loop():
    rng = np.random.default_rng(0)
    T, B = 37, 5
    r = rng.normal(size=(T, B)).astype(np.float32)
    v = rng.normal(size=(T, B)).astype(np.float32)
    done = rng.random((T, B)) < 0.15
    term = done & (rng.random((T, B)) < 0.5)
    got = common.lambda_returns(
        jnp.asarray(r), jnp.asarray(v), jnp.asarray(term), jnp.asarray(done), 0.97, 0.9
    )
    for b in range(B):
        want = _python_lambda_returns(r[:, b], v[:, b], term[:, b], done[:, b], 0.97, 0.9)
        np.testing.assert_allclose(np.asarray(got[:, b]), want, rtol=1e-5, atol=1e-5)


def test_lambda_one_is_the_discounted_return_and_zero_is_td():
    r = jnp.array([1.0, 0.0, 2.0, 0.5])
    v = jnp.array([0.3, -0.2, 0.7, 1.5])
    no = jnp.zeros(4, bool)
    mc = common.lambda_returns(r, v, no, no, 0.9, 1.0)
    np.testing.assert_allclose(mc[0], 1 + 0.9**2 * 2 + 0.9**3 * 0.5 + 0.9**4 * 1.5, rtol=1e-6)
    td = common.lambda_returns(r, v, no, no, 0.9, 0.0)
    np.testing.assert_allclose(td, r + 0.9 * v, rtol=1e-6)


def _critic_and_params(A=4, D=6, U=3, hidden=32, max_agents=None, seed=0):
    critic = POCACritic(num_actions=U, max_agents=max_agents or A, hidden=hidden, layers=2, heads=4)
    k = jax.random.PRNGKey(seed)
    obs = jax.random.normal(k, (A, D))
    params = critic.init(k, obs, jnp.zeros((A,), jnp.int32), jnp.ones((A,), bool))
    return critic, params


def _random_batch(key, B, A, D, U):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, (B, A, D))
    actions = jax.random.randint(k2, (B, A), 0, U)
    active = jax.random.bernoulli(k3, 0.7, (B, A)).at[:, 0].set(True)
    return obs, actions, active


def test_critic_is_permutation_invariant_over_agents():
    A, D, U = 5, 6, 3
    critic, params = _critic_and_params(A, D, U)
    obs, actions, active = _random_batch(jax.random.PRNGKey(1), 8, A, D, U)
    perm = jnp.array([3, 0, 4, 1, 2])
    v, b = critic.apply(params, obs, actions, active)
    vp, bp = critic.apply(params, obs[:, perm], actions[:, perm], active[:, perm])
    np.testing.assert_allclose(vp, v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(bp, b[:, perm], rtol=1e-5, atol=1e-5)


def test_critic_ignores_extra_inactive_slots_whatever_they_hold():
    A, D, U, pad = 3, 6, 3, 4
    critic, params = _critic_and_params(A, D, U, max_agents=A)
    obs, actions, active = _random_batch(jax.random.PRNGKey(2), 8, A, D, U)
    junk = 100.0 * jax.random.normal(jax.random.PRNGKey(3), (8, pad, D))
    obs_p = jnp.concatenate([obs, junk], axis=1)
    actions_p = jnp.concatenate([actions, jnp.ones((8, pad), jnp.int32)], axis=1)
    active_p = jnp.concatenate([active, jnp.zeros((8, pad), bool)], axis=1)
    v, b = critic.apply(params, obs, actions, active)
    vp, bp = critic.apply(params, obs_p, actions_p, active_p)
    np.testing.assert_allclose(vp, v, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(bp[:, :A], b, rtol=1e-5, atol=1e-5)


def test_counterfactual_sets_equal_attention_over_each_set_built_by_hand():
    A, H = 4, 16
    rsa = ResidualSelfAttention(H, 4)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(7), 3)
    own, other = jax.random.normal(k1, (2, A, H)), jax.random.normal(k2, (2, A, H))
    mask = jnp.array([[True, True, False, True], [False, True, True, True]])
    params = rsa.init(k3, own, mask)
    fast = rsa.apply(params, own, other, mask, method=ResidualSelfAttention.counterfactual)
    for j in range(A):
        entities = other.at[:, j].set(own[:, j])
        np.testing.assert_allclose(fast[:, j], rsa.apply(params, entities, mask), rtol=1e-5, atol=1e-5)


def _sets_both_ways(A, H=16, batch=6, qk_scale=1.0, seed=0):
    """The counterfactual-and-value sets by the per-set einsum and by the leave-one-out
    mixing, with a mask holding an all-dead row, an all-live row and random rows."""
    rsa = ResidualSelfAttention(H, 4)
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(seed), 4)
    own, other = jax.random.normal(k1, (batch, A, H)), jax.random.normal(k2, (batch, A, H))
    mask = jax.random.bernoulli(k4, 0.6, (batch, A)).at[0].set(False).at[1].set(True)
    params = rsa.init(k3, own, mask)
    scale = lambda path, x: x * qk_scale if path[1].key in ("query", "key") else x
    params = jax.tree_util.tree_map_with_path(scale, params)
    per_set = jax.jit(
        lambda p, o, t: rsa.apply(p, o, t, counterfactual_sets(A), mask, method=ResidualSelfAttention.sets)
    )
    loo = jax.jit(
        lambda p, o, t: rsa.apply(p, o, t, mask, method=ResidualSelfAttention.counterfactual_and_value)
    )
    return per_set, loo, (params, own, other), np.asarray(mask).any(-1)


@pytest.mark.parametrize("A", [1, 5, 17])
def test_leave_one_out_mixing_equals_the_per_set_einsum_with_its_gradients(A):
    per_set, loo, args, has_live = _sets_both_ways(A)
    want, got = per_set(*args), loo(*args)
    assert got.shape == (6, A + 1, A, 16)
    assert np.all(np.isfinite(got))  # the all-dead row too
    np.testing.assert_allclose(got[has_live], want[has_live], rtol=1e-5, atol=2e-6)
    # A set without a live key is meaningless (callers pool it with the mask); leave it out.
    w = jax.random.normal(jax.random.PRNGKey(1), want.shape) * has_live[:, None, None, None]
    loss = lambda f: jax.jit(jax.grad(lambda *a: jnp.sum(f(*a) * w), argnums=(0, 1, 2)))
    grads = [loss(f)(*args) for f in (per_set, loo)]
    leaves = [jax.tree.leaves(g) for g in grads]
    scale = max(float(np.abs(g).max()) for g in leaves[0])  # some leaves are 0 up to rounding
    for g_want, g_got in zip(*leaves, strict=True):
        assert np.all(np.isfinite(g_got))
        np.testing.assert_allclose(g_got, g_want, rtol=1e-4, atol=1e-5 * scale)


def test_leave_one_out_mixing_stays_accurate_when_attention_is_peaked():
    # Query and key weights x20: scores of a few hundred, softmaxes with one weight
    # near 1, where "sum of all keys minus key j" would cancel catastrophically.
    per_set, loo, args, has_live = _sets_both_ways(12, qk_scale=20.0, batch=32, seed=3)
    want, got = per_set(*args), loo(*args)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[has_live], want[has_live], atol=2e-4)


def test_the_critic_switches_to_leave_one_out_mixing_at_its_threshold(monkeypatch):
    A, D, U = LEAVE_ONE_OUT_FROM, 5, 3
    critic, params = _critic_and_params(A, D, U)
    obs, actions, active = _random_batch(jax.random.PRNGKey(11), 4, A, D, U)
    fast = jax.jit(critic.apply)(params, obs, actions, active)
    monkeypatch.setattr(networks, "LEAVE_ONE_OUT_FROM", A + 1)  # the per-set einsum instead
    slow = jax.jit(critic.apply)(params, obs, actions, active)
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n_in, n_out", [(5, 4), (5, 5), (5, 9)])  # narrower, equal, wider output
def test_matmul_has_the_gradient_of_a_plain_product_also_under_vmap(n_in, n_out):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(12), 3)
    x, w = jax.random.normal(k1, (3, 7, n_in)), jax.random.normal(k2, (n_in, n_out))
    g = jax.random.normal(k3, (3, 7, n_out))
    for f in (networks.matmul, jax.vmap(networks.matmul, in_axes=(0, None))):
        want = jax.grad(lambda x, w: jnp.sum(jnp.matmul(x, w) * g), argnums=(0, 1))(x, w)
        got = jax.grad(lambda x, w, f=f: jnp.sum(f(x, w) * g), argnums=(0, 1))(x, w)
        np.testing.assert_allclose(f(x, w), x @ w, rtol=1e-6)
        for a, b in zip(got, want, strict=True):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _naive_attention(x, mask, params, heads=4):
    """The textbook block, written out: LN, Q/K/V, softmax, W_o, residual, LN."""
    p = params["params"]
    ln = lambda y: (y - y.mean(-1, keepdims=True)) / jnp.sqrt(y.var(-1, keepdims=True) + 1e-5)
    h = ln(x)
    H = x.shape[-1]
    q, k, v = (h @ p[n]["kernel"] + p[n]["bias"] for n in ("query", "key", "value"))
    split = lambda y: y.reshape(y.shape[:-1] + (heads, H // heads))
    s = jnp.einsum("nhd,mhd->hnm", split(q), split(k)) / jnp.sqrt(float(H))
    s = jnp.where(mask[None, None, :], s, -1e6)
    o = jnp.einsum("hnm,mhd->nhd", jax.nn.softmax(s, -1), split(v)).reshape(x.shape)
    return ln(o @ p["out_kernel"] + p["out_bias"] + h)


def test_attention_block_matches_the_textbook_formula():
    H = 16
    x = jax.random.normal(jax.random.PRNGKey(8), (5, H))
    mask = jnp.array([True, False, True, True, False])
    rsa = ResidualSelfAttention(H, 4)
    params = rsa.init(jax.random.PRNGKey(9), x, mask)
    np.testing.assert_allclose(rsa.apply(params, x, mask), _naive_attention(x, mask, params), atol=1e-4)


@pytest.mark.parametrize("A", [3, LEAVE_ONE_OUT_FROM])
def test_baseline_of_j_ignores_j_action_but_not_others(A):
    D, U = 6, 4
    critic, params = _critic_and_params(A, D, U)
    obs, actions, _ = _random_batch(jax.random.PRNGKey(4), 1, A, D, U)
    active = jnp.ones((1, A), bool)
    apply = jax.jit(critic.apply)
    _, b = apply(params, obs, actions, active)
    changed = actions.at[0, 0].set((actions[0, 0] + 1) % U)
    _, b2 = apply(params, obs, changed, active)
    np.testing.assert_allclose(b2[0, 0], b[0, 0], rtol=1e-6)  # agent 0's own action is marginalised
    assert not np.allclose(b2[0, 1:], b[0, 1:])  # the others' baselines see it


@pytest.mark.parametrize("A", [4, LEAVE_ONE_OUT_FROM])
def test_empty_sets_are_finite_with_finite_gradients(A):
    D, U = 6, 3
    critic, params = _critic_and_params(A, D, U)
    obs = jnp.zeros((2, A, D))
    actions = jnp.zeros((2, A), jnp.int32)
    active = jnp.zeros((2, A), bool)
    v, b = jax.jit(critic.apply)(params, obs, actions, active)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(b))

    def loss(p):
        v, b = critic.apply(p, obs, actions, active)
        return jnp.sum(v) + jnp.sum(b)

    grads = jax.jit(jax.grad(loss))(params)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
    x = jnp.ones((3, A, 8))
    out = ResidualSelfAttention(8, 4).init_with_output(jax.random.PRNGKey(0), x, jnp.zeros((3, A), bool))[0]
    assert np.all(np.isfinite(out))
    assert np.all(masked_mean(x, jnp.zeros((3, A), bool)) == 0.0)


def test_inactive_slots_get_no_gradient():
    A, D, U = 4, 6, 3
    critic, params = _critic_and_params(A, D, U)
    obs, actions, active = _random_batch(jax.random.PRNGKey(5), 8, A, D, U)
    G = jax.random.normal(jax.random.PRNGKey(6), (8,))

    def loss(obs):
        v, b = critic.apply(params, obs, actions, active)
        return jnp.mean((G - v) ** 2) + common.masked_mean((G[:, None] - b) ** 2, active)

    g = jax.grad(loss)(obs)
    assert np.all(np.asarray(g)[~np.asarray(active)] == 0.0)
    assert np.any(np.asarray(g)[np.asarray(active)] != 0.0)


def test_ppo_policy_loss_on_a_hand_computed_case():
    # ratios e^{0.5}=1.6487 (A=+1, clipped at 1.2), e^{-0.5}=0.6065 (A=+1, unclipped
    # min), e^{0.1}=1.1052 (A=-2, unclipped), and an inactive entry with a huge value.
    new = jnp.array([0.5, -0.5, 0.1, 9.0])
    old = jnp.zeros(4)
    adv = jnp.array([1.0, 1.0, -2.0, 100.0])
    mask = jnp.array([True, True, True, False])
    loss, clip_frac = common.ppo_policy_loss(new, old, adv, mask, 0.2)
    want = -(1.2 * 1.0 + np.exp(-0.5) * 1.0 + np.exp(0.1) * -2.0) / 3
    np.testing.assert_allclose(loss, want, rtol=1e-6)
    np.testing.assert_allclose(clip_frac, 2 / 3, rtol=1e-6)


def test_normalize_is_zero_mean_unit_std_and_safe_when_empty():
    x = jnp.array([1.0, 2.0, 3.0, 50.0])
    m = jnp.array([True, True, True, False])
    y = common.normalize(x, m)
    np.testing.assert_allclose(jnp.mean(y[:3]), 0.0, atol=1e-6)
    np.testing.assert_allclose(jnp.std(y[:3]), 1.0, rtol=1e-4)
    assert y[3] == 0.0
    assert np.all(common.normalize(x, jnp.zeros(4, bool)) == 0.0)


def test_masked_actions_have_zero_probability_and_no_nan():
    logits = jnp.where(jnp.array([True, False, True]), jnp.array([0.3, 5.0, -0.1]), -1e9)
    logp, ent = common.log_prob_and_entropy(logits, jnp.array(0))
    assert np.isfinite(logp) and np.isfinite(ent)
    assert jnp.exp(jax.nn.log_softmax(logits))[1] == 0.0
    all_masked = jnp.full((3,), -1e9)
    assert np.all(np.isfinite(common.log_prob_and_entropy(all_masked, jnp.array(1))))


@pytest.mark.parametrize("bad", [jnp.nan])
def test_masked_mean_ignores_masked_nan_free_values(bad):
    x = jnp.array([1.0, 3.0, 0.0])
    assert common.masked_mean(x, jnp.array([True, True, False])) == 2.0
