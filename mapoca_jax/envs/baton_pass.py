"""Baton Pass: agents are created and leave mid-episode, passing the baton on.

A JAX-native grid version of the paper's Baton Pass (Cohen et al. 2022) that keeps
its structure: an agent that eats the food turns the button off; an agent that
presses the off button brings a *new* agent into the world and the food back;
every agent can eat once and press once, so the group only keeps scoring if each
newcomer carries on, and spent agents should leave (walk into a wall: every wall
is an exit) because every live agent costs the group a little each step. An agent
that presses and leaves earns its credit only after it is gone (posthumous credit
assignment). Because eating needs the food (button on) and pressing needs the
button off, the two alternate, and at any moment at most one live agent can still
eat and at most one can still press: the newest one. The score is a relay.

Arena
    A ``size x size`` grid (default 9) inside four walls, and every wall is an
    exit, as in the original (each of its four walls removes an agent that touches
    it): an agent that moves off the grid walks into a wall and leaves. No cell is
    an exit: an agent ``k`` cells in from a wall (``k = 0`` on an edge cell) is
    ``k + 1`` moves from leaving. Cells may hold several agents. The food,
    the button, the first agent and every newcomer lie in the *court*, the cells at
    least ``margin`` (default 2) in from the walls: a ``(size - 2 margin)``-wide
    square (5 x 5 by default). With ``random_layout`` (default) the food, the button
    and the first agent are three distinct court cells drawn uniformly at each
    reset; otherwise they are the original's: the food and the button on the middle
    row ``size // 2``, ``max(size // 4, margin)`` cells in from the left and the
    right wall, the first agent in the centre (food ``(2, 4)``, button ``(6, 4)``,
    agent ``(4, 4)`` by default). The food always reappears on its own cell. The
    button is "on" exactly while the food is present.

Rules, in the order applied within one step
    1. Every live agent moves one cell (no-op, up, down, left, right). A move off
       the grid is a walk into a wall: the agent leaves, its slot becomes free
       (inactive).
    2. Eat: if the food is present and live agents with ``can_eat`` stand on it, the
       lowest such slot eats it: group reward +1, the food disappears, the button
       turns off, that agent's ``can_eat`` becomes false. Other agents on the food
       cell do nothing.
    3. Press: if the button is off and live agents with ``can_press`` stand on it,
       the lowest such slot presses it, provided a slot is free: a new agent (with
       ``can_eat`` and ``can_press``) appears in the lowest free slot, on a random
       court cell at Chebyshev distance ``spawn_distance`` from the button, never
       on the food; the food reappears, the button turns on, and the presser's
       ``can_press`` becomes false. When every slot is taken nothing happens (the
       button stays off and the presser keeps its flag) until an agent leaves. A
       slot freed by leaving in step 1 can be refilled in step 3.
    4. Group penalty ``-live_penalty * N / max_steps`` with ``N`` the number of live
       agents after step 3 (see *Scaling*).
    5. The episode terminates when no live agent can still eat or press (this
       includes "no agent left"), and is truncated when ``max_food`` foods have been
       eaten or after ``max_steps`` steps.
    Individual rewards are always 0; the group reward of one step lies in
    ``[-live_penalty * max_agents / max_steps, 1]``.

Scaling
    The original court is about 40 units across; an agent at full speed covers
    roughly 3.5 units per decision (a velocity change of 3 per physics step against
    a drag of 4, 5 physics steps per decision), so the court is about 12 decisions
    wide, the food and the button are 20 units (about 6 decisions) apart and 10
    units (about 3 decisions) from the nearest wall, and a newcomer appears 3 units
    (about a cell) from the button. Those proportions would give about 11 cells;
    the default is 9, with a margin of 2 that keeps the food and the button at
    least 3 moves from leaving. The size and the margin were set by measurement:
    where court cells lie on the edge (one move from
    leaving), an agent that errs now and then walks out while it still has work. The
    scripted policy below, with each action replaced by a uniformly random one with
    probability 0.1, ended early (terminated before the food cap) in this share of
    its first episodes (2048, ``max_steps = 2000``): with ``margin = 0``, 61% (size
    7), 57% (9), 50% (11), 46% (13); with ``margin = 1``, 4.9% (9) and 5.0% (11);
    with ``margin = 2``, 0.2% (9 and 11); with ``margin = 3``, 0% (11). What
    matters is the distance from the court to the walls, not the size. Between 9
    and 11 with a margin of 2 the difference is how far a learner must explore:
    MA-POCA with the default ``TrainConfig`` (seed 0) reached a return of 15
    after 290k env steps on 9 x 9 (5 x 5 court), while on 11 x 11 (7 x 7 court)
    it was still at 2.2 after 750k, so 9 it is, the smallest size at which the
    spawn ring fits (``spawn_distance`` 2 needs a 5-cell court).
    ``spawn_distance`` is 2: the original's 3 units are about one cell, which would
    put the newcomer next to the button and the presser; 2 keeps them apart, and
    the ring keeps at least 5 court cells wherever the button is (16 in the middle
    of the court). ``view_radius`` 8 sees the whole default grid, as the original's
    rays (70 units long) see its whole court: an agent at the food always sees the
    button. The original gives ``-2.5 * N / 20000`` per physics step over at most
    20000 physics steps (4000 decisions), i.e. an agent that stays alive the whole
    episode costs the group 2.5. Here the same total is spread over ``max_steps``
    decisions: ``-live_penalty * N / max_steps`` per step with ``live_penalty =
    2.5``. The food cap (20) is the original's. ``max_steps`` (300) is the scaled
    time limit: the scripted policy reaches the cap within it in every episode,
    with a median of 122 steps, so a live agent costs a group that relays at that
    pace about 1.0, not 2.5. The original's agent
    count is unbounded; here ``max_agents`` padded slots (default 6) bound it; 6
    leave a learner room to be slow to leave while keeping the critic, whose cost
    grows with the square of the slot count (the cube for the per-agent baselines),
    cheap on a CPU.

Observation of agent ``i`` (all egocentric; ``R = view_radius``; an entity is
visible when its Chebyshev distance is at most ``R``; invisible entries are 0)
    ====================  =====  ==============================================
    wall distances        4      (x, size-1-x, y, size-1-y) / (size-1); every
                                 wall is an exit, so these say how far the
                                 nearest exits are
    own flags             2      (can_eat, can_press)
    food                  3      (dx / R, dy / R, visible); absent food is
                                 invisible
    button                4      (dx / R, dy / R, visible, visible and off)
    per other agent       3 x    (dx / R, dy / R, visible), slots
                          (A-1)  i+1, i+2, ... (mod A); free slots invisible
    ====================  =====  ==============================================
    ``obs_dim = 13 + 3 (A - 1)``: 28 for the default ``A = max_agents = 6``. The
    original's 13 rays over 140 degrees (tags agent, wall, food, button-off,
    button-on, exit) stacked 3 frames, plus its velocity, become this view; the
    can-eat / can-press flags are the original's.

Actions: one branch of 5 (no-op, up, down, left, right); free slots' actions are
ignored. The original has 2 branches x 3 (move forward / back / none, rotate left /
right / none) of a body with a heading; a grid without headings needs only the 4
moves and the no-op.

Info (scalars per step): ``success`` (1 when the food cap is reached),
``food_eaten``, ``spawned`` (0 or 1 each), ``exited`` (agents that left) and
``num_live`` (live agents after the step).

Parameters (``envs.make("baton_pass", **overrides)``)
    max_agents (6), size (9), view_radius (8), margin (2, at most
    ``(size - 3) // 2``), spawn_distance (2, at most ``(size - 2 margin) // 2``),
    max_food (20), live_penalty (2.5), random_layout (True), max_steps (300).

Reference returns with the defaults (first episodes of 2048 environments, one
layout each, :meth:`BatonPass.scripted_episodes` with ``jax.random.PRNGKey(0)``)
    :meth:`BatonPass.greedy_actions` (a full-state scripted policy: eat if you can,
    else press if you can, else walk into the nearest wall; an agent with work left
    never walks off the grid): 18.41 (20.0 foods, the cap in every episode, 122
    steps to it at the median; with the fixed layout 18.21, the cap always, in 158
    steps). The same with 10% uniformly random actions: 18.18, the cap in 99.8%,
    ended early in 0.2%. Uniformly random actions (``evaluate.first_episodes``):
    0.01 (the first agent walks out after 32 steps on average). The paper's trained MA-POCA
    reaches 15 on the original. Leaving at once scores about 0, as random does: a
    local optimum a learner may fall into.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mapoca_jax.envs import core
from mapoca_jax.envs.grid import MOVES, uniform_index, wall_distances
from mapoca_jax.envs.registry import register


@dataclasses.dataclass(frozen=True)
class BatonPassParams:
    max_agents: int = 6
    size: int = 9
    view_radius: int = 8
    margin: int = 2
    spawn_distance: int = 2
    max_food: int = 20
    live_penalty: float = 2.5
    random_layout: bool = True
    max_steps: int = 300

    def validate(self) -> None:
        core.require(self.max_agents >= 2, f"max_agents must be >= 2, got {self.max_agents}")
        core.require(self.size >= 5, f"size must be >= 5, got {self.size}")
        core.require(self.view_radius >= 1, f"view_radius must be >= 1, got {self.view_radius}")
        court = self.size - 2 * self.margin  # the court's width
        core.require(
            self.margin >= 0 and court >= 3,
            f"margin must be in [0, (size - 3) // 2] = [0, {(self.size - 3) // 2}], got {self.margin}",
        )
        # court // 2 keeps at least 2 * spawn_distance + 1 >= 3 ring cells in the court
        # wherever the button is, so one is free of the food
        core.require(
            1 <= self.spawn_distance <= court // 2,
            f"spawn_distance must be in [1, (size - 2 margin) // 2] = [1, {court // 2}], "
            f"got {self.spawn_distance}",
        )
        core.require(self.max_food >= 1, f"max_food must be >= 1, got {self.max_food}")
        core.require(self.live_penalty >= 0.0, f"live_penalty must be >= 0, got {self.live_penalty}")
        core.require(self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}")


@struct.dataclass
class BatonPassState:
    agent_pos: jax.Array  # [A, 2] int32, inside the grid
    active: jax.Array  # [A] bool, the slot holds a live agent
    can_eat: jax.Array  # [A] bool, false in free slots
    can_press: jax.Array  # [A] bool, false in free slots
    food_pos: jax.Array  # [2] int32
    button_pos: jax.Array  # [2] int32
    food_present: jax.Array  # [] bool; the button is "on" exactly while this holds
    foods_eaten: jax.Array  # [] int32
    time: jax.Array  # [] int32


def _ring(radius: int) -> np.ndarray:
    """Offsets ``[8 r, 2]`` at Chebyshev distance exactly ``radius``."""
    r = np.arange(-radius, radius + 1)
    dx, dy = np.meshgrid(r, r, indexing="ij")
    keep = np.maximum(np.abs(dx), np.abs(dy)) == radius
    return np.stack([dx[keep], dy[keep]], -1).astype(np.int32)


def _inside(pos: jax.Array, size: int) -> jax.Array:
    """``pos [..., 2]`` -> ``[...]`` bool: the cell lies on the grid."""
    return jnp.all((pos >= 0) & (pos < size), -1)


def _steps_to_leave(pos: jax.Array, size: int) -> jax.Array:
    """``pos [..., 2]`` -> ``[...]``: moves an agent there needs to leave (walk into
    the nearest wall); 0 off the grid."""
    near = jnp.minimum(pos, size - 1 - pos).min(-1) + 1
    return jnp.where(_inside(pos, size), near, 0)


class BatonPass(core.Env):
    name = "baton_pass"
    info_keys = ("success", "food_eaten", "spawned", "exited", "num_live")

    def __init__(self, params: BatonPassParams):
        super().__init__(params)
        p = params
        A = p.max_agents
        self.num_agents = A
        self.num_actions = 5
        self.obs_dim = 13 + 3 * (A - 1)
        self._ring = jnp.asarray(_ring(p.spawn_distance))  # [K, 2]
        self._scripted_runs: dict = {}  # num_envs -> compiled scripted_episodes
        S = p.size
        # the original's court: food and button on the middle row, a quarter of the
        # way in from opposite walls (at least margin), the first agent in the centre
        x = max(S // 4, p.margin)
        fixed = [[x, S // 2], [S - 1 - x, S // 2], [S // 2, S // 2]]
        self._fixed_layout = jnp.array(fixed, jnp.int32)

    # -- reset ---------------------------------------------------------------------
    def _reset(self, key: jax.Array) -> BatonPassState:
        p = self.params
        A, S = self.num_agents, p.size
        if p.random_layout:
            # three distinct cells (food, button, first agent), drawn one after
            # another without replacement: the j-th is the r_j-th still free cell.
            M = S - 2 * p.margin
            N = M * M
            ranks = uniform_index(jax.random.uniform(key, (3,)), jnp.arange(N, N - 3, -1))
            cells = [ranks[0]]
            for j in range(1, 3):
                c = ranks[j]
                for taken in jnp.sort(jnp.stack(cells)):
                    c = c + (c >= taken)
                cells.append(c)
            cells = jnp.stack(cells)
            layout = (p.margin + jnp.stack([cells % M, cells // M], -1)).astype(jnp.int32)
        else:
            layout = self._fixed_layout
        first = jnp.arange(A) == 0
        return BatonPassState(
            agent_pos=jnp.zeros((A, 2), jnp.int32).at[0].set(layout[2]),
            active=first,
            can_eat=first,
            can_press=first,
            food_pos=layout[0],
            button_pos=layout[1],
            food_present=jnp.ones((), bool),
            foods_eaten=jnp.zeros((), jnp.int32),
            time=jnp.zeros((), jnp.int32),
        )

    # -- one step ------------------------------------------------------------------
    def _spawn_cell(self, key: jax.Array, s: BatonPassState) -> jax.Array:
        """A random cell at distance ``spawn_distance`` from the button, at least
        ``margin`` cells in from the walls, not the food (one exists for every layout,
        see validate)."""
        p = self.params
        cand = s.button_pos + self._ring  # [K, 2]
        ok = _inside(cand - p.margin, p.size - 2 * p.margin) & ~jnp.all(cand == s.food_pos, -1)
        r = uniform_index(jax.random.uniform(key, ()), jnp.sum(ok))
        return cand[jnp.argmax(jnp.cumsum(ok) > r)]

    def _transition(self, key: jax.Array, s: BatonPassState, actions: jax.Array) -> core.Transition:
        p = self.params
        A, S = self.num_agents, p.size
        slots = jnp.arange(A)
        live = s.active
        # 1. move; a move off the grid walks into a wall: the agent leaves
        moved = s.agent_pos + jnp.asarray(MOVES)[jnp.clip(actions, 0, 4)] * live[:, None]
        exits = live & ~_inside(moved, S)
        pos = jnp.clip(moved, 0, S - 1)
        live = live & ~exits
        can_eat = s.can_eat & live
        can_press = s.can_press & live
        # 2. eat
        eaters = can_eat & jnp.all(pos == s.food_pos, -1) & s.food_present
        ate = jnp.any(eaters)
        can_eat = can_eat & ~(ate & (slots == jnp.argmax(eaters)))
        food_present = s.food_present & ~ate
        foods_eaten = s.foods_eaten + ate.astype(jnp.int32)
        # 3. press (needs a free slot)
        pressers = can_press & jnp.all(pos == s.button_pos, -1) & ~food_present
        pressed = jnp.any(pressers) & ~jnp.all(live)
        can_press = can_press & ~(pressed & (slots == jnp.argmax(pressers)))
        born = pressed & (slots == jnp.argmax(~live))
        pos = jnp.where(born[:, None], self._spawn_cell(key, s), pos)
        live = live | born
        can_eat = can_eat | born
        can_press = can_press | born
        food_present = food_present | pressed
        # 4. penalty, 5. ends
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
            spawned=born,
        )

    # -- observation ---------------------------------------------------------------
    def _observe(self, s: BatonPassState) -> tuple[jax.Array, jax.Array, jax.Array]:
        p = self.params
        A = self.num_agents
        R = float(p.view_radius)
        pos = s.agent_pos  # [A, 2]
        # entities k: food, button, then the other slots i+1, i+2, ... (mod A)
        mates = jnp.stack([jnp.roll(pos, -k, axis=0) for k in range(1, A)], 1)  # [A, A-1, 2]
        mates_on = jnp.stack([jnp.roll(s.active, -k) for k in range(1, A)], 1)  # [A, A-1]
        fixed = jnp.stack([s.food_pos, s.button_pos])  # [2, 2]
        targets = jnp.concatenate([jnp.broadcast_to(fixed, (A, 2, 2)), mates], 1)  # [A, K, 2]
        fixed_on = jnp.stack([s.food_present, jnp.ones((), bool)])
        present = jnp.concatenate([jnp.broadcast_to(fixed_on, (A, 2)), mates_on], 1)  # [A, K]
        offset = targets - pos[:, None, :]
        v = (present & (jnp.max(jnp.abs(offset), -1) <= p.view_radius)).astype(jnp.float32)
        seen = jnp.stack([offset[..., 0] * v / R, offset[..., 1] * v / R, v], -1)  # [A, K, 3]
        flags = jnp.stack([s.can_eat, s.can_press], -1).astype(jnp.float32)
        walls = wall_distances(pos, p.size).astype(jnp.float32)
        button_off = v[:, 1:2] * (~s.food_present).astype(jnp.float32)
        obs = jnp.concatenate(
            [walls, flags, seen[:, 0], seen[:, 1], button_off, seen[:, 2:].reshape(A, -1)], -1
        )
        action_mask = jnp.ones((A, self.num_actions), bool)
        return obs, s.active, action_mask

    # -- a scripted reference policy -----------------------------------------------
    def greedy_actions(self, s: BatonPassState) -> jax.Array:
        """A full-state scripted policy ``[A] int32`` (jittable, for tests and
        reference returns): an agent that can eat walks to the present food, else one
        that can press walks to the button, else it walks into the nearest wall and
        leaves. An agent with work left never walks off the grid."""
        S = self.params.size
        to_food = s.can_eat & s.food_present
        working = to_food | s.can_press
        target = jnp.where(to_food[:, None], s.food_pos, s.button_pos)  # [A, 2]
        new = s.agent_pos[:, None, :] + MOVES[None]  # [A, 5, 2]
        to_target = jnp.abs(new - target[:, None, :]).sum(-1) + 1000 * ~_inside(new, S)
        cost = jnp.where(working[:, None], to_target, _steps_to_leave(new, S))  # [A, 5]
        return jnp.argmin(cost, axis=-1).astype(jnp.int32)

    def scripted_episodes(self, key: jax.Array, num_envs: int, random_share: float = 0.0) -> dict:
        """First episodes of ``num_envs`` vmapped environments under
        :meth:`greedy_actions`, each agent's action replaced by a uniformly random one
        with probability ``random_share``; arrays ``[num_envs]`` of the team
        ``return``, ``foods``, ``capped`` (the food cap ended it), ``early`` (it
        terminated: no live agent could still eat or press) and ``length``. One
        compilation per ``num_envs``."""
        if num_envs not in self._scripted_runs:
            self._scripted_runs[num_envs] = jax.jit(functools.partial(self._scripted_run, num_envs))
        return jax.device_get(self._scripted_runs[num_envs](key, jnp.float32(random_share)))

    def _scripted_run(self, num_envs: int, key: jax.Array, random_share: jax.Array) -> dict:
        k_reset, k_steps = jax.random.split(key)
        state, _ = jax.vmap(self.reset)(jax.random.split(k_reset, num_envs))
        zeros = jnp.zeros((num_envs,), jnp.float32)
        ended = jnp.zeros((num_envs,), bool)

        def body(carry, k):
            state, ret, foods, capped, early, length, ended = carry
            k_act, k_rand, k_step = jax.random.split(k, 3)
            shape = (num_envs, self.num_agents)
            explore = jax.random.uniform(k_act, shape) < random_share
            rand = jax.random.randint(k_rand, shape, 0, self.num_actions)
            actions = jnp.where(explore, rand, jax.vmap(self.greedy_actions)(state))
            state, ts = jax.vmap(self.step_no_reset)(jax.random.split(k_step, num_envs), state, actions)
            on = ~ended
            ret = ret + on * ts.group_reward
            foods = foods + on * ts.info["food_eaten"]
            capped = capped | (on & (ts.info["success"] > 0))
            early = early | (on & ts.terminated)
            return (state, ret, foods, capped, early, length + on, ended | ts.done), None

        carry = (state, zeros, zeros, ended, ended, zeros, ended)
        carry, _ = jax.lax.scan(body, carry, jax.random.split(k_steps, self.max_steps))
        names = ("return", "foods", "capped", "early", "length")
        return dict(zip(names, carry[1:6], strict=True))

    # -- rendering -----------------------------------------------------------------
    def render(self, state: BatonPassState, cell: int = 32) -> np.ndarray:
        """RGB frame ``[(size + 2) cell, (size + 2) cell, 3]``: the walls all round
        (every one an exit) black, food green, button red when off / dark green when
        on, agents blue (dark: can eat, medium: can only press, light grey: spent)."""
        s = jax.device_get(state)
        S = self.params.size
        img = np.full((S + 2, S + 2, 3), 20, np.uint8)
        img[1:-1, 1:-1] = 235

        def paint(xy, color):
            x, y = int(xy[0]), int(xy[1])
            img[S - y, x + 1] = color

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


register("baton_pass", BatonPass, BatonPassParams())
