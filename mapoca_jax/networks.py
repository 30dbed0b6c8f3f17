"""Networks: the decentralised actor and the MA-POCA critic, from small blocks.

All modules act on arrays with any leading batch axes; the agent axis ``A`` is the
one before the feature axis. Masks are boolean ``[..., A]`` arrays that travel with
the data; every masked reduction is finite when the mask is all false.

The MA-POCA critic (Cohen et al. 2022, Sec. 4; ML-Agents ``poca``) shares one
body and one head between the value of the group and every agent's baseline::

    g(o)    = swish(W_g o)                         observation encoder
    f(o, a) = swish(W_f [o, onehot(a)])            observation-action encoder
    V(s)    = head(MLP(pool(RSA({g(o^i) : i active}))), c)
    b^j(s)  = head(MLP(pool(RSA({g(o^j)} + {f(o^i, a^i) : i != j, i active}))), c)

with ``RSA`` a residual self-attention block, ``pool`` the masked mean over the
set and ``c = 2 n / N - 1`` the number ``n`` of live agents normalised by the
critic's ``max_agents`` ``N``.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

# Kaiming-normal (He) initialisation, as ML-Agents uses for its linear layers.
kaiming = nn.initializers.variance_scaling(2.0, "fan_in", "normal")
MASKED_LOGIT = -1e9  # logit of an unavailable action: finite, so no NaN anywhere
MASKED_SCORE = -1e6  # attention score of a masked key (ML-Agents' choice)


def masked_mean(x: jax.Array, mask: jax.Array, axis: int = -2) -> jax.Array:
    """Mean of ``x [..., N, H]`` over the entities where ``mask [..., N]``.

    An empty set gives 0 (never NaN)."""
    m = jnp.expand_dims(mask, -1).astype(x.dtype)
    total = jnp.sum(x * m, axis=axis)
    count = jnp.maximum(jnp.sum(m, axis=axis), 1.0)
    return total / count


class MLP(nn.Module):
    """Dense layers with Swish activations and Kaiming-normal init."""

    features: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.features:
            x = nn.swish(nn.Dense(width, kernel_init=kaiming)(x))
        return x


class Actor(nn.Module):
    """Decentralised policy on an agent's own observation (parameters shared).

    ``obs [..., D]``, ``action_mask [..., U]`` -> logits ``[..., U]`` in which
    unavailable actions have logit ``MASKED_LOGIT``."""

    num_actions: int
    hidden: int = 64
    layers: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action_mask: jax.Array) -> jax.Array:
        x = MLP([self.hidden] * self.layers)(obs)
        logits = nn.Dense(self.num_actions, kernel_init=nn.initializers.normal(0.01))(x)
        return jnp.where(action_mask, logits, MASKED_LOGIT)


class ResidualSelfAttention(nn.Module):
    """Masked multi-head self-attention with a residual connection (ML-Agents' RSA).

    ``x [..., N, H]`` and ``mask [..., N]`` -> ``[..., N, H]``:
    ``LN(x + W_o MHA(LN(x)))`` with LayerNorms without learnable scale or bias,
    scores divided by ``sqrt(H)`` (the full embedding size, as ML-Agents does) and
    masked keys set to ``MASKED_SCORE``. Rows of masked entities are computed but
    meaningless; callers pool with the same mask."""

    heads: int = 4

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        H = x.shape[-1]
        if H % self.heads:
            raise ValueError(f"embedding size {H} is not divisible by {self.heads} heads")
        norm = lambda y: nn.LayerNorm(use_scale=False, use_bias=False)(y)
        h = norm(x)
        split = lambda y: y.reshape(y.shape[:-1] + (self.heads, H // self.heads))
        q = split(nn.Dense(H, kernel_init=kaiming, name="query")(h))
        k = split(nn.Dense(H, kernel_init=kaiming, name="key")(h))
        v = split(nn.Dense(H, kernel_init=kaiming, name="value")(h))
        scores = jnp.einsum("...qhd,...khd->...hqk", q, k) / jnp.sqrt(float(H))
        scores = jnp.where(mask[..., None, None, :], scores, MASKED_SCORE)
        weights = jax.nn.softmax(scores, axis=-1)
        out = jnp.einsum("...hqk,...khd->...qhd", weights, v).reshape(x.shape)
        out = nn.Dense(H, kernel_init=kaiming, name="out")(out)
        return norm(out + h)


class POCACritic(nn.Module):
    """The MA-POCA critic: group value and per-agent counterfactual baselines.

    ``obs [..., A, D]``, ``actions [..., A] int``, ``active [..., A] bool`` ->
    ``(value [...], baseline [..., A])``. Set ``with_baseline=False`` for the value
    alone (used to bootstrap from final observations). Entries of ``baseline`` for
    inactive agents are finite but meaningless.

    ``max_agents`` fixes the normalisation of the live-agent count, so that padding
    a batch with more inactive slots changes neither output."""

    num_actions: int
    max_agents: int
    hidden: int = 64
    layers: int = 2
    heads: int = 4

    def setup(self) -> None:
        self.obs_encoder = nn.Dense(self.hidden, kernel_init=kaiming)
        self.obs_action_encoder = nn.Dense(self.hidden, kernel_init=kaiming)
        self.attention = ResidualSelfAttention(self.heads)
        self.body = MLP([self.hidden] * self.layers)
        self.head = nn.Dense(1, kernel_init=kaiming)

    def _readout(self, entities: jax.Array, mask: jax.Array) -> jax.Array:
        """``entities [..., N, H]``, ``mask [..., N]`` -> scalar ``[...]``."""
        pooled = masked_mean(self.attention(entities, mask), mask)
        count = jnp.sum(mask, axis=-1, keepdims=True).astype(pooled.dtype)
        features = jnp.concatenate([self.body(pooled), 2.0 * count / self.max_agents - 1.0], axis=-1)
        return self.head(features)[..., 0]

    def value(self, obs: jax.Array, active: jax.Array) -> jax.Array:
        return self._readout(nn.swish(self.obs_encoder(obs)), active)

    def __call__(
        self, obs: jax.Array, actions: jax.Array, active: jax.Array, with_baseline: bool = True
    ) -> tuple[jax.Array, jax.Array | None]:
        g = nn.swish(self.obs_encoder(obs))  # [..., A, H]
        value = self._readout(g, active)
        if not with_baseline:
            return value, None
        A = obs.shape[-2]
        onehot = jax.nn.one_hot(actions, self.num_actions, dtype=obs.dtype)
        f = nn.swish(self.obs_action_encoder(jnp.concatenate([obs, onehot], axis=-1)))  # [..., A, H]
        # Set j (axis -3) holds agent j by observation and every other agent i by
        # observation-action: entities [..., j, i, H].
        own = jnp.eye(A, dtype=bool)[:, :, None]
        entities = jnp.where(own, g[..., None, :, :], f[..., None, :, :])
        mask = jnp.broadcast_to(active[..., None, :], active.shape[:-1] + (A, A))
        baseline = self._readout(entities, mask)  # [..., A]
        return value, baseline
