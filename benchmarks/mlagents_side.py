"""The ML-Agents half of ``peer_mlagents.py``: one POCA update of ML-Agents 1.1.0
(PyTorch), run in the peer's own virtual environment (it needs ``mlagents`` and
``torch``, and must not import jax or this project).

    PEER/bin/python benchmarks/mlagents_side.py --width 64 --threads 1 --reps 3

It builds ML-Agents' own ``POCATrainer`` for one behaviour with Dungeon Escape's
shapes (one vector observation of 25 floats, one discrete branch of 5 actions,
groups of 3), fills its update buffer with synthetic but well-formed trajectories
(every agent alive, a group reward at each trajectory's end), and times the two
phases of an update as ML-Agents runs them:

- ``evaluate``: ``optimizer.get_trajectory_and_baseline_value_estimates`` on every
  trajectory (the centralised value, each agent's baseline and the bootstrap
  value), which the trainer calls as trajectories arrive;
- ``process``: the whole ``_process_trajectory`` of every trajectory (the
  evaluation above, then lambda-returns and advantages, appended to the buffer);
- ``update``: ``_update_policy``: advantage normalisation, then ``num_epoch``
  passes over the shuffled buffer in minibatches of ``batch_size``, one Adam step
  of ``TorchPOCAOptimizer.update`` each.

Prints one JSON object: the medians over ``--reps`` rounds (after one warm-up
round) in seconds, and the settings.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import warnings

import numpy as np

OBS, ACTIONS, AGENTS = 25, 5, 3


def build_trainer(width: int, buffer_size: int, batch_size: int, epochs: int, seed: int = 0):
    from mlagents.trainers.behavior_id_utils import BehaviorIdentifiers
    from mlagents.trainers.poca.optimizer_torch import POCASettings
    from mlagents.trainers.poca.trainer import POCATrainer
    from mlagents.trainers.settings import NetworkSettings, TrainerSettings
    from mlagents_envs.base_env import (
        ActionSpec,
        BehaviorSpec,
        DimensionProperty,
        ObservationSpec,
        ObservationType,
    )

    spec = BehaviorSpec(
        [ObservationSpec((OBS,), (DimensionProperty.NONE,), ObservationType.DEFAULT, "obs")],
        ActionSpec(0, (ACTIONS,)),
    )
    settings = TrainerSettings(
        trainer_type="poca",
        hyperparameters=POCASettings(batch_size=batch_size, buffer_size=buffer_size, num_epoch=epochs),
        network_settings=NetworkSettings(hidden_units=width, num_layers=2),
    )
    trainer = POCATrainer("dungeon", 100, settings, True, False, seed, tempfile.mkdtemp())
    behavior = BehaviorIdentifiers.from_name_behavior_id("dungeon?team=0")
    trainer.add_policy(behavior, trainer.create_policy(behavior, spec))
    return trainer


def synthetic_trajectories(rng: np.random.Generator, count: int, length: int) -> list:
    """``count`` trajectories of ``length`` steps, agents ``0..AGENTS-1`` in turn,
    each step with its two groupmates' observations and actions."""
    from mlagents.trainers.torch_entities.action_log_probs import LogProbsTuple
    from mlagents.trainers.trajectory import AgentExperience, AgentStatus, Trajectory
    from mlagents_envs.base_env import ActionTuple

    no_continuous = np.zeros(0, np.float32)

    def obs():
        return [rng.standard_normal(OBS).astype(np.float32)]

    def action():
        return ActionTuple(continuous=no_continuous, discrete=rng.integers(0, ACTIONS, (1,)).astype(np.int32))

    out = []
    for i in range(count):
        steps = []
        for t in range(length):
            mates = [AgentStatus(obs(), 0.0, action(), False) for _ in range(AGENTS - 1)]
            steps.append(
                AgentExperience(
                    obs=obs(),
                    reward=0.0,
                    done=t == length - 1,
                    action=action(),
                    action_probs=LogProbsTuple(
                        continuous=no_continuous, discrete=np.full((1,), -np.log(ACTIONS), np.float32)
                    ),
                    action_mask=[np.zeros(ACTIONS, bool)],  # True would mask an action out
                    prev_action=np.zeros(1, np.float32),
                    interrupted=False,
                    memory=np.zeros(0, np.float32),
                    group_status=mates,
                    group_reward=float(t == length - 1),
                )
            )
        next_group = [obs() for _ in range(AGENTS - 1)]
        out.append(Trajectory(steps, obs(), next_group, f"agent-{i % AGENTS}", "dungeon?team=0"))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--trajectories", type=int, default=180, help="of --length steps each")
    parser.add_argument("--length", type=int, default=68)
    parser.add_argument("--batch-size", type=int, default=1020, help="agent experiences a minibatch")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(args.threads)
    buffer_size = args.trajectories * args.length
    trainer = build_trainer(args.width, buffer_size, args.batch_size, args.epochs)
    optimizer = trainer.optimizer
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {"evaluate": [], "process": [], "update": []}
    for rep in range(args.reps + 1):  # the first round warms up
        trajectories = synthetic_trajectories(rng, args.trajectories, args.length)
        buffers = [t.to_agentbuffer() for t in trajectories]
        t0 = time.perf_counter()
        for t, b in zip(trajectories, buffers, strict=True):
            optimizer.get_trajectory_and_baseline_value_estimates(b, t.next_obs, t.next_group_obs, True)
        t1 = time.perf_counter()
        for t in trajectories:
            trainer._process_trajectory(t)
        t2 = time.perf_counter()
        assert trainer.update_buffer.num_experiences == buffer_size
        trainer._update_policy()
        t3 = time.perf_counter()
        if rep:
            times["evaluate"].append(t1 - t0)
            times["process"].append(t2 - t1)
            times["update"].append(t3 - t2)
    result = {k: statistics.median(v) for k, v in times.items()}
    result.update(
        width=args.width,
        threads=args.threads,
        experiences=buffer_size,
        minibatch=args.batch_size,
        epochs=args.epochs,
        torch=torch.__version__,
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
