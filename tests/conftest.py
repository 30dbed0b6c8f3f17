"""The tiny configs the tests share (``TrainConfig`` fields; ``from conftest import TINY``).

The other shared helpers are in ``training_processes.py`` (training in
subprocesses, ``flags`` for the command line)."""

# 16 updates of 8 envs x 16 steps: a whole run (compile included) in seconds on CPU.
TINY = dict(total_steps=2048, num_envs=8, num_steps=16, num_minibatches=2, hidden=16, num_epochs=1)
# A grid member: 8 updates, one hidden layer (a vmapped grid compiles several programs).
TINY_GRID = {**TINY, "total_steps": 1024, "layers": 1}
# Independent PPO, 8 updates fetched 2 at a time: the sharding is the same for every
# algorithm, and its program compiles several times faster than MA-POCA's.
TINY_IPPO = {"algo": "ippo", **TINY, "total_steps": 8 * 128, "log_every": 2}
