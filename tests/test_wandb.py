"""``--wandb PROJECT``: the metrics rows and the config reach a Weights & Biases run,
a resumed run continues it, and a missing package is one line.

The package is optional (the ``[wandb]`` extra) and not installed by the test
extra, so the calls are checked against a stand-in module that records them; the
last test runs the real package offline where it is installed."""

import csv
import glob
import json
import os
import sys
import types

import pytest
from conftest import TINY_IPPO
from training_processes import flags
from training_processes import train_fails_with as fails_with

from mapoca_jax.train import main

ARGS = [*flags({**TINY_IPPO, "env": "dungeon_escape"}), "--quiet"]


class Recorder:
    """What a ``wandb.init`` run object is given."""

    def __init__(self, **init):
        self.init, self.logged, self.summary, self.exit_code = init, [], {}, "not finished"

    def log(self, data, step):
        self.logged.append((step, dict(data)))

    def finish(self, exit_code=0):
        self.exit_code = exit_code


@pytest.fixture
def fake_wandb(monkeypatch):
    module = types.ModuleType("wandb")
    module.runs = []
    module.Settings = lambda **kw: kw

    def init(**kw):
        module.runs.append(Recorder(**kw))
        return module.runs[-1]

    module.init = init
    monkeypatch.setitem(sys.modules, "wandb", module)
    return module


def _metrics(run):
    with open(run / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_the_rows_and_the_config_reach_the_wandb_run_and_a_resume_continues_it(tmp_path, fake_wandb):
    out = tmp_path / "run"
    assert main([*ARGS, "--out", str(out), "--wandb", "proj", "--wandb-mode", "offline"]) == 0
    (run,) = fake_wandb.runs
    run_id = json.loads((out / "wandb.json").read_text())["id"]
    assert run.init["project"] == "proj" and run.init["mode"] == "offline" and run.init["id"] == run_id
    assert run.init["dir"] == str(out) and run.init["resume"] == "allow"
    assert run.init["config"] == json.loads((out / "config.json").read_text())
    rows = _metrics(out)
    assert [step for step, _ in run.logged] == [int(r["env_steps"]) for r in rows]
    for (_, data), row in zip(run.logged, rows, strict=True):
        assert data["train/policy_loss"] == float(row["policy_loss"])
        assert data["train/entropy"] == float(row["entropy"])
        if row["episode_return"] not in ("", "nan"):
            assert data["episode/episode_return"] == float(row["episode_return"])
    summary = json.loads((out / "summary.json").read_text())
    assert run.summary["final_episode_return"] == summary["final_episode_return"]
    assert run.exit_code == 0

    # A resumed run (here: to a larger budget) logs on to the same W&B run.
    steps = 2 * TINY_IPPO["total_steps"]
    assert main(["--resume", str(out), "--total-steps", str(steps), "--quiet", "--wandb", "proj"]) == 0
    first, resumed = fake_wandb.runs
    assert resumed.init["id"] == run_id and resumed.init["mode"] is None
    assert [s for s, _ in resumed.logged] == [int(r["env_steps"]) for r in _metrics(out)][len(rows) :]


def test_without_the_package_wandb_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    out = tmp_path / "run"
    fails_with(capsys, [*ARGS, "--out", str(out), "--wandb", "proj"], "pip install 'mapoca-jax[wandb]'")
    assert not out.exists()
    alone = [*ARGS, "--out", str(out), "--wandb-mode", "offline"]
    fails_with(capsys, alone, "--wandb-mode goes with --wandb")


def test_the_real_package_logs_offline_without_a_network(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "run"
    assert main([*ARGS, "--out", str(out), "--wandb", "proj", "--wandb-mode", "offline"]) == 0
    run_id = json.loads((out / "wandb.json").read_text())["id"]
    (record,) = glob.glob(os.path.join(out, "wandb", f"offline-run-*-{run_id}", f"run-{run_id}.wandb"))
    assert os.path.getsize(record) > 0
