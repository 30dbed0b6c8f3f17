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


def _layer_norm(x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """LayerNorm over the last axis without learnable scale or bias."""
    mean = jnp.mean(x, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps)


def select_own(own: jax.Array, other: jax.Array, trailing: int) -> jax.Array:
    """Counterfactual sets from two per-agent arrays ``[..., A, *rest]``.

    Returns ``[..., A, A, *rest]`` where entry ``(j, i)`` is ``own[i]`` if
    ``i == j`` else ``other[i]``; ``trailing = len(rest)``."""
    A = own.shape[-1 - trailing]
    eye = jnp.eye(A, dtype=bool).reshape((A, A) + (1,) * trailing)
    return jnp.where(eye, jnp.expand_dims(own, -2 - trailing), jnp.expand_dims(other, -2 - trailing))


class ResidualSelfAttention(nn.Module):
    """Masked multi-head self-attention with a residual connection (ML-Agents' RSA).

    ``x [..., N, H]`` and ``mask [..., N]`` -> ``[..., N, H]``:
    ``LN(h + W_o MHA(h))`` with ``h = LN(x)``, LayerNorms without learnable scale or
    bias, scores divided by ``sqrt(H)`` (the full embedding size, as ML-Agents does)
    and masked keys set to ``MASKED_SCORE``. Rows of masked entities are computed
    but meaningless; callers pool with the same mask.

    Everything linear is done per entity: the output projection is applied to the
    values before they are mixed, ``W_o sum_k w_qk v_k = sum_k w_qk (W_o v_k)``
    (per head), so that :meth:`counterfactual` can build ``A`` sets of ``A``
    entities from the projections of only ``2 A`` entities."""

    embed: int
    heads: int = 4

    def setup(self) -> None:
        if self.embed % self.heads:
            raise ValueError(f"embedding size {self.embed} is not divisible by {self.heads} heads")
        self.query = nn.Dense(self.embed, kernel_init=kaiming)
        self.key = nn.Dense(self.embed, kernel_init=kaiming)
        self.value = nn.Dense(self.embed, kernel_init=kaiming)
        self.out_kernel = self.param("out_kernel", kaiming, (self.embed, self.embed))
        self.out_bias = self.param("out_bias", nn.initializers.zeros, (self.embed,))

    def _entities(self, x: jax.Array):
        """Per-entity work: ``h = LN(x)``, queries and keys ``[..., N, heads, H/heads]``
        and output-projected values ``[..., N, heads, H]``."""
        heads, d = self.heads, self.embed // self.heads
        h = _layer_norm(x)
        split = lambda y: y.reshape(y.shape[:-1] + (heads, d))
        values = split(self.value(h))
        projected = jnp.einsum("...nhd,hdo->...nho", values, self.out_kernel.reshape(heads, d, self.embed))
        return h, split(self.query(h)), split(self.key(h)), projected

    def _mix(self, h, q, k, u, mask):
        scores = jnp.einsum("...qhd,...khd->...hqk", q, k) / jnp.sqrt(float(self.embed))
        scores = jnp.where(mask[..., None, None, :], scores, MASKED_SCORE)
        weights = jax.nn.softmax(scores, axis=-1)
        out = jnp.einsum("...hqk,...kho->...qo", weights, u) + self.out_bias
        return _layer_norm(out + h)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        return self._mix(*self._entities(x), mask)

    def counterfactual(self, own: jax.Array, other: jax.Array, mask: jax.Array) -> jax.Array:
        """The attention of ``A`` sets at once: set ``j`` holds ``own[j]`` and
        ``other[i]`` for ``i != j``. ``own, other [..., A, H]``, ``mask [..., A]`` ->
        ``[..., A (set), A (entity), H]``; equal to calling the block on each set."""
        h_o, q_o, k_o, u_o = self._entities(own)
        h_x, q_x, k_x, u_x = self._entities(other)
        set_mask = jnp.broadcast_to(mask[..., None, :], mask.shape + mask.shape[-1:])
        return self._mix(
            select_own(h_o, h_x, 1),
            select_own(q_o, q_x, 2),
            select_own(k_o, k_x, 2),
            select_own(u_o, u_x, 2),
            set_mask,
        )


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
        self.attention = ResidualSelfAttention(self.hidden, self.heads)
        self.body = MLP([self.hidden] * self.layers)
        self.head = nn.Dense(1, kernel_init=kaiming)

    def _readout(self, attended: jax.Array, mask: jax.Array) -> jax.Array:
        """Attended entities ``[..., N, H]``, ``mask [..., N]`` -> scalar ``[...]``."""
        pooled = masked_mean(attended, mask)
        count = jnp.sum(mask, axis=-1, keepdims=True).astype(pooled.dtype)
        features = jnp.concatenate([self.body(pooled), 2.0 * count / self.max_agents - 1.0], axis=-1)
        return self.head(features)[..., 0]

    def value(self, obs: jax.Array, active: jax.Array) -> jax.Array:
        g = nn.swish(self.obs_encoder(obs))
        return self._readout(self.attention(g, active), active)

    def __call__(
        self, obs: jax.Array, actions: jax.Array, active: jax.Array, with_baseline: bool = True
    ) -> tuple[jax.Array, jax.Array | None]:
        g = nn.swish(self.obs_encoder(obs))  # [..., A, H]
        value = self._readout(self.attention(g, active), active)
        if not with_baseline:
            return value, None
        onehot = jax.nn.one_hot(actions, self.num_actions, dtype=obs.dtype)
        f = nn.swish(self.obs_action_encoder(jnp.concatenate([obs, onehot], axis=-1)))  # [..., A, H]
        # Set j holds agent j by observation and every other agent by observation-action.
        attended = self.attention.counterfactual(g, f, active)  # [..., A (set), A, H]
        set_mask = jnp.broadcast_to(active[..., None, :], active.shape + active.shape[-1:])
        return value, self._readout(attended, set_mask)  # [..., A]


# -- building blocks of the baselines' critics ----------------------------------------


def absorbing_state(obs: jax.Array, active: jax.Array) -> jax.Array:
    """The fixed-size input of an absorbing-state critic: every slot is present.

    ``obs [..., A, D]``, ``active [..., A]`` -> ``[..., A, D + 1]``: a live slot is
    ``[o^i, 0]``, a dead or absent slot the absorbing state ``[0, ..., 0, 1]`` (zero
    observation plus a "dead" flag), whatever its observation held. Nothing is
    masked downstream: the critic sees dead slots as entities like any other."""
    live = active[..., None]
    return jnp.concatenate([jnp.where(live, obs, 0.0), (~live).astype(obs.dtype)], axis=-1)


def flatten_agents(x: jax.Array) -> jax.Array:
    """``[..., A, F] -> [..., A * F]``: the concatenation of every slot's features."""
    return x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))


class ValueMLP(nn.Module):
    """A scalar head on an MLP: ``x [..., F] -> [...]`` (Swish, Kaiming init).

    The baselines' value functions: on an agent's own observation (IPPO), on the
    concatenated absorbing-state observations (MAPPO, COMA's state value)."""

    hidden: int = 64
    layers: int = 2

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.Dense(1, kernel_init=kaiming)(MLP([self.hidden] * self.layers)(x))[..., 0]
