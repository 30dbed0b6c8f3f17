"""Baton Pass: agents are created and leave mid-episode, passing the baton on.

A JAX-native grid version of the paper's Baton Pass (Cohen et al. 2022) that keeps
its structure: an agent that eats the food turns the button off; an agent that
presses the off button brings a *new* agent into the world and the food back;
every agent can eat once and press once, so the group only keeps scoring if each
newcomer carries on, and spent agents should leave (walk into the exit) because
every live agent costs the group a little each step. An agent that presses and
leaves earns its credit only after it is gone (posthumous credit assignment).
Because eating needs the food (button on) and pressing needs the button off, the
two alternate, and at any moment at most one live agent can still eat and at most
one can still press: the newest one. The score is a relay.

Arena
    A ``size x size`` grid (default 7), walls all round; cells may hold several
    agents. The food, the button and the exit are three distinct cells, and the
    first agent starts on a fourth; with ``random_layout`` (default) the four are
    drawn uniformly at each reset, otherwise they are fixed (food ``(1, size-2)``,
    button ``(size-2, size-2)``, exit ``(0, 0)``, first agent ``(size//2,
    size//2)``). The food always reappears on its own cell. The button is "on"
    exactly while the food is present.

Rules, in the order applied within one step
    1. Every live agent moves one cell (no-op, up, down, left, right; clipped at the
       walls).
    2. Exit: a live agent on the exit cell leaves: its slot becomes free (inactive).
    3. Eat: if the food is present and live agents with ``can_eat`` stand on it, the
       lowest such slot eats it: group reward +1, the food disappears, the button
       turns off, that agent's ``can_eat`` becomes false. Other agents on the food
       cell do nothing.
    4. Press: if the button is off and live agents with ``can_press`` stand on it,
       the lowest such slot presses it, provided a slot is free: a new agent (with
       ``can_eat`` and ``can_press``) appears in the lowest free slot, on a random
       cell at Chebyshev distance ``spawn_distance`` from the button (inside the
       grid, never on the food or the exit), the food reappears, the button turns
       on, and the presser's ``can_press`` becomes false. When every slot is taken
       nothing happens (the button stays off and the presser keeps its flag) until
       an agent leaves. A slot freed by an exit in step 2 can be refilled in step 4.
    5. Group penalty ``-live_penalty * N / max_steps`` with ``N`` the number of live
       agents after step 4 (see *Scaling*).
    6. The episode terminates when no live agent can still eat or press (this
       includes "no agent left"), and is truncated when ``max_food`` foods have been
       eaten or after ``max_steps`` steps.
    Individual rewards are always 0; the group reward of one step lies in
    ``[-live_penalty * max_agents / max_steps, 1]``.

Scaling
    The original gives ``-2.5 * N / 20000`` per physics step over at most 20000
    physics steps (4000 decisions), i.e. an agent that stays alive the whole episode
    costs the group 2.5. Here the same total is spread over ``max_steps`` decisions:
    ``-live_penalty * N / max_steps`` per step with ``live_penalty = 2.5``. The food
    cap (20) is the original's. ``max_steps`` (200) is the scaled time limit: the
    scripted policy below reaches the cap within it on two layouts in three. The
    original's agent count is unbounded; here ``max_agents`` padded slots (default
    6) bound it. The scripted policy peaks at 2.3 live agents on average (at all 6
    where food and button are close and the exit far); 6 slots leave a learner
    room to be slow to leave while keeping the critic, whose cost grows with the
    square of the slot count (the cube for the per-agent baselines), cheap on a CPU.

Observation of agent ``i`` (all egocentric; ``R = view_radius``; an entity is
visible when its Chebyshev distance is at most ``R``; invisible entries are 0)
    ====================  =====  ==============================================
    wall distances        4      (x, size-1-x, y, size-1-y) / (size-1)
    own flags             2      (can_eat, can_press)
    food                  3      (dx / R, dy / R, visible); absent food is
                                 invisible
    button                4      (dx / R, dy / R, visible, visible and off)
    exit                  3      (dx / R, dy / R, visible)
    per other agent       3 x    (dx / R, dy / R, visible), slots
                          (A-1)  i+1, i+2, ... (mod A); free slots invisible
    ====================  =====  ==============================================
    ``obs_dim = 16 + 3 (A - 1)``: 31 for the default ``A = max_agents = 6``. The
    original's 13 rays over 140 degrees (tags agent, wall, food, button-off,
    button-on, exit) stacked 3 frames, plus its velocity, become this local view;
    the can-eat / can-press flags are the original's.

Actions: one branch of 5 (no-op, up, down, left, right); free slots' actions are
ignored. The original has 2 branches x 3 (move forward / back / none, rotate left /
right / none) of a body with a heading; a grid without headings needs only the 4
moves and the no-op.

Info (scalars per step): ``success`` (1 when the food cap is reached),
``food_eaten``, ``spawned`` (0 or 1 each), ``exited`` (agents that left) and
``num_live`` (live agents after the step).

Parameters (``envs.make("baton_pass", **overrides)``)
    max_agents (6), size (7), view_radius (3), spawn_distance (2, at most
    ``size // 2``; the original's 3 units from the button), max_food (20),
    live_penalty (2.5), random_layout (True), max_steps (200).

Reference returns with the defaults (mean over 2048 episodes, one per layout)
    uniformly random actions: -0.91 (0.58 foods; the live penalty outweighs the
    food it stumbles on, and it often walks into the exit early);
    :meth:`BatonPass.greedy_actions` (a full-state scripted policy: eat if you
    can, else press if you can, else walk to the exit, stepping around it): 15.6
    (18.6 foods, the cap in 66% of the episodes; with the fixed layout 15.7, the
    cap always). The paper's trained MA-POCA reaches 15 on the original. Leaving
    at once scores about 0, above random: a local optimum a learner may fall into.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mapoca_jax.envs import core
from mapoca_jax.envs.grid import MOVES, uniform_index


@dataclasses.dataclass(frozen=True)
class BatonPassParams:
    max_agents: int = 6
    size: int = 7
    view_radius: int = 3
    spawn_distance: int = 2
    max_food: int = 20
    live_penalty: float = 2.5
    random_layout: bool = True
    max_steps: int = 200

    def validate(self) -> None:
        core.require(self.max_agents >= 2, f"max_agents must be >= 2, got {self.max_agents}")
        core.require(self.size >= 5, f"size must be >= 5, got {self.size}")
        core.require(self.view_radius >= 1, f"view_radius must be >= 1, got {self.view_radius}")
        # size // 2 keeps at least 2 * spawn_distance + 1 ring cells inside the grid
        # wherever the button is, so one is free of the food and the exit
        core.require(
            1 <= self.spawn_distance <= self.size // 2,
            f"spawn_distance must be in [1, size // 2] = [1, {self.size // 2}], got {self.spawn_distance}",
        )
        core.require(self.max_food >= 1, f"max_food must be >= 1, got {self.max_food}")
        core.require(self.live_penalty >= 0.0, f"live_penalty must be >= 0, got {self.live_penalty}")
        core.require(self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")


@struct.dataclass
class BatonPassState:
    agent_pos: jax.Array  # [A, 2] int32
    active: jax.Array  # [A] bool, the slot holds a live agent
    can_eat: jax.Array  # [A] bool, false in free slots
    can_press: jax.Array  # [A] bool, false in free slots
    food_pos: jax.Array  # [2] int32
    button_pos: jax.Array  # [2] int32
    exit_pos: jax.Array  # [2] int32
    food_present: jax.Array  # [] bool; the button is "on" exactly while this holds
    foods_eaten: jax.Array  # [] int32
    time: jax.Array  # [] int32


def _ring(radius: int) -> np.ndarray:
    """Offsets ``[8 r, 2]`` at Chebyshev distance exactly ``radius``."""
    r = np.arange(-radius, radius + 1)
    dx, dy = np.meshgrid(r, r, indexing="ij")
    keep = np.maximum(np.abs(dx), np.abs(dy)) == radius
    return np.stack([dx[keep], dy[keep]], -1).astype(np.int32)


class BatonPass(core.Env):
    name = "baton_pass"
    info_keys = ("success", "food_eaten", "spawned", "exited", "num_live")

    def __init__(self, params: BatonPassParams):
        super().__init__(params)
        p = params
        A = p.max_agents
        self.num_agents = A
        self.num_actions = 5
        self.obs_dim = 16 + 3 * (A - 1)
        self._ring = jnp.asarray(_ring(p.spawn_distance))  # [K, 2]
        S = p.size
        self._fixed_layout = jnp.array([[1, S - 2], [S - 2, S - 2], [0, 0], [S // 2, S // 2]], jnp.int32)

    # -- reset ---------------------------------------------------------------------
    def _reset(self, key: jax.Array) -> BatonPassState:
        p = self.params
        A, S = self.num_agents, p.size
        if p.random_layout:
            # four distinct cells (food, button, exit, first agent), drawn one after
            # another without replacement: the j-th is the r_j-th still free cell.
            N = S * S
            ranks = uniform_index(jax.random.uniform(key, (4,)), jnp.arange(N, N - 4, -1))
            cells = [ranks[0]]
            for j in range(1, 4):
                c = ranks[j]
                for taken in jnp.sort(jnp.stack(cells)):
                    c = c + (c >= taken)
                cells.append(c)
            cells = jnp.stack(cells)
            layout = jnp.stack([cells % S, cells // S], -1).astype(jnp.int32)
        else:
            layout = self._fixed_layout
        first = jnp.arange(A) == 0
        return BatonPassState(
            agent_pos=jnp.zeros((A, 2), jnp.int32).at[0].set(layout[3]),
            active=first,
            can_eat=first,
            can_press=first,
            food_pos=layout[0],
            button_pos=layout[1],
            exit_pos=layout[2],
            food_present=jnp.ones((), bool),
            foods_eaten=jnp.zeros((), jnp.int32),
            time=jnp.zeros((), jnp.int32),
        )

    # -- one step ------------------------------------------------------------------
    def _spawn_cell(self, key: jax.Array, s: BatonPassState) -> jax.Array:
        """A random cell at distance ``spawn_distance`` from the button, inside the
        grid, not the food or the exit (one exists for every layout, see validate)."""
        cand = s.button_pos + self._ring  # [K, 2]
        ok = jnp.all((cand >= 0) & (cand < self.params.size), -1)
        ok = ok & ~jnp.all(cand == s.food_pos, -1) & ~jnp.all(cand == s.exit_pos, -1)
        r = uniform_index(jax.random.uniform(key, ()), jnp.sum(ok))
        return cand[jnp.argmax(jnp.cumsum(ok) > r)]

    def _transition(self, key: jax.Array, s: BatonPassState, actions: jax.Array) -> core.Transition:
        p = self.params
        A, S = self.num_agents, p.size
        slots = jnp.arange(A)
        live = s.active
        # 1. move
        moves = jnp.asarray(MOVES)[jnp.clip(actions, 0, 4)] * live[:, None]
        pos = jnp.clip(s.agent_pos + moves, 0, S - 1)
        # 2. exit
        exits = live & jnp.all(pos == s.exit_pos, -1)
        live = live & ~exits
        can_eat = s.can_eat & live
        can_press = s.can_press & live
        # 3. eat
        eaters = can_eat & jnp.all(pos == s.food_pos, -1) & s.food_present
        ate = jnp.any(eaters)
        can_eat = can_eat & ~(ate & (slots == jnp.argmax(eaters)))
        food_present = s.food_present & ~ate
        foods_eaten = s.foods_eaten + ate.astype(jnp.int32)
        # 4. press (needs a free slot)
        pressers = can_press & jnp.all(pos == s.button_pos, -1) & ~food_present
        pressed = jnp.any(pressers) & ~jnp.all(live)
        can_press = can_press & ~(pressed & (slots == jnp.argmax(pressers)))
        born = pressed & (slots == jnp.argmax(~live))
        pos = jnp.where(born[:, None], self._spawn_cell(key, s), pos)
        live = live | born
        can_eat = can_eat | born
        can_press = can_press | born
        food_present = food_present | pressed
        # 5. penalty, 6. ends
        num_live = jnp.sum(live)
        group_reward = ate.astype(jnp.float32) - p.live_penalty * num_live / p.max_steps
        terminated = ~jnp.any(live & (can_eat | can_press))
        capped = foods_eaten >= p.max_food
        s = BatonPassState(
            agent_pos=pos,
            active=live,
            can_eat=can_eat,
            can_press=can_press,
            food_pos=s.food_pos,
            button_pos=s.button_pos,
            exit_pos=s.exit_pos,
            food_present=food_present,
            foods_eaten=foods_eaten,
            time=s.time + 1,
        )
        info = {
            "success": capped.astype(jnp.float32),
            "food_eaten": ate.astype(jnp.float32),
            "spawned": pressed.astype(jnp.float32),
            "exited": jnp.sum(exits).astype(jnp.float32),
            "num_live": num_live.astype(jnp.float32),
        }
        return core.Transition(
            state=s,
            reward=jnp.zeros((A,), jnp.float32),
            group_reward=group_reward.astype(jnp.float32),
            terminated=terminated,
            truncated=capped,
            info=info,
        )

    # -- observation ---------------------------------------------------------------
    def _observe(self, s: BatonPassState) -> tuple[jax.Array, jax.Array, jax.Array]:
        p = self.params
        A = self.num_agents
        R, m = float(p.view_radius), float(p.size - 1)
        pos = s.agent_pos  # [A, 2]
        # entities k: food, button, exit, then the other slots i+1, i+2, ... (mod A)
        mates = jnp.stack([jnp.roll(pos, -k, axis=0) for k in range(1, A)], 1)  # [A, A-1, 2]
        mates_on = jnp.stack([jnp.roll(s.active, -k) for k in range(1, A)], 1)  # [A, A-1]
        fixed = jnp.stack([s.food_pos, s.button_pos, s.exit_pos])  # [3, 2]
        targets = jnp.concatenate([jnp.broadcast_to(fixed, (A, 3, 2)), mates], 1)  # [A, K, 2]
        fixed_on = jnp.stack([s.food_present, jnp.ones((), bool), jnp.ones((), bool)])
        present = jnp.concatenate([jnp.broadcast_to(fixed_on, (A, 3)), mates_on], 1)  # [A, K]
        offset = targets - pos[:, None, :]
        v = (present & (jnp.max(jnp.abs(offset), -1) <= p.view_radius)).astype(jnp.float32)
        seen = jnp.stack([offset[..., 0] * v / R, offset[..., 1] * v / R, v], -1)  # [A, K, 3]
        x, y = pos[:, 0].astype(jnp.float32), pos[:, 1].astype(jnp.float32)
        flags = [s.can_eat.astype(jnp.float32), s.can_press.astype(jnp.float32)]
        own = jnp.stack([x / m, (m - x) / m, y / m, (m - y) / m, *flags], -1)  # walls, flags
        button_off = v[:, 1:2] * (~s.food_present).astype(jnp.float32)
        obs = jnp.concatenate([own, seen[:, :2].reshape(A, 6), button_off, seen[:, 2:].reshape(A, -1)], -1)
        action_mask = jnp.ones((A, self.num_actions), bool)
        return obs, s.active, action_mask

    # -- a scripted reference policy -----------------------------------------------
    def greedy_actions(self, s: BatonPassState) -> jax.Array:
        """A full-state scripted policy ``[A] int32`` (jittable, for tests and
        reference returns): an agent that can eat walks to the present food, else one
        that can press walks to the button, else it walks to the exit; it never
        steps on the exit by accident (shortest paths around that one cell)."""
        S = self.params.size
        to_food = s.can_eat & s.food_present
        target = jnp.where(
            to_food[:, None], s.food_pos, jnp.where(s.can_press[:, None], s.button_pos, s.exit_pos)
        )  # [A, 2]
        new = jnp.clip(s.agent_pos[:, None, :] + MOVES[None], 0, S - 1)  # [A, 5, 2]
        t = target[:, None, :]
        e = s.exit_pos
        dist = jnp.abs(new - t).sum(-1)  # [A, 5]
        going_out = jnp.all(target == e, -1)[:, None]

        def blocked(ax: int) -> jax.Array:
            """The exit lies strictly between ``new`` and ``t`` on one line along ``ax``."""
            other = 1 - ax
            lo, hi = jnp.minimum(new[..., ax], t[..., ax]), jnp.maximum(new[..., ax], t[..., ax])
            same_line = (new[..., other] == t[..., other]) & (t[..., other] == e[other])
            return same_line & (lo < e[ax]) & (e[ax] < hi)

        detour = 2 * (blocked(0) | blocked(1))
        on_exit = jnp.all(new == e, -1)
        cost = dist + jnp.where(going_out, 0, detour + 1000 * on_exit)
        return jnp.argmin(cost, axis=-1).astype(jnp.int32)

    # -- rendering -----------------------------------------------------------------
    def render(self, state: BatonPassState, cell: int = 32) -> np.ndarray:
        """RGB frame: food green, button red when off / dark green when on, exit black,
        agents blue (dark: can eat, medium: can only press, light grey: spent)."""
        s = jax.device_get(state)
        S = self.params.size
        img = np.full((S, S, 3), 235, np.uint8)

        def paint(xy, color):
            x, y = int(xy[0]), int(xy[1])
            img[S - 1 - y, x] = color

        paint(s.exit_pos, (20, 20, 20))
        paint(s.button_pos, (30, 120, 40) if bool(s.food_present) else (220, 40, 40))
        if bool(s.food_present):
            paint(s.food_pos, (90, 220, 90))
        for i in range(self.num_agents):
            if bool(s.active[i]):
                if bool(s.can_eat[i]):
                    color = (20, 60, 200)
                elif bool(s.can_press[i]):
                    color = (90, 150, 240)
                else:
                    color = (170, 185, 210)
                paint(s.agent_pos[i], color)
        img = np.kron(img, np.ones((cell, cell, 1), np.uint8))
        img[::cell, :] = 200
        img[:, ::cell] = 200
        return img


core.register("baton_pass", BatonPass, BatonPassParams())
