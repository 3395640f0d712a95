"""``ramu crpo-estimate``: CRPO's estimate of a checkpoint split by when each replay state was stored
(deep/run/diagnose.py). Checked against the replay buffer's own writes, the run's episode log and critics
set to a known value."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from deep.agent.replay import ReplayBuffer
from deep.cli import main
from deep.figures.curves import read_training
from deep.run.diagnose import bucket_rows, buffer_steps, estimate_by_age
from deep.run.train import RunConfig, train

EPISODE = 50
# Tight constraint (|x| >= 0.02 m), so the early random steps violate; the ring wraps (150 < 200 steps).
TINY = RunConfig("cartpole_swingup", algo="safe", steps=200, initial_steps=100, block=50, checkpoint_every=50,
                 episode_steps=EPISODE, buffer_size=150, safety_coeff=0.01, hidden=16, batch_size=16,
                 action_samples=4, threads=1)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("crpo_estimate") / "run"
    train([TINY], [run_dir], progress=False)
    return run_dir


@pytest.mark.parametrize("capacity, steps", [(10, 7), (10, 10), (5, 12), (4, 9)])
def test_buffer_steps_are_the_steps_the_replay_buffer_wrote(capacity, steps):
    buffer = ReplayBuffer(capacity, 1, 1, torch.device("cpu"))
    for start in range(0, steps, 3):  # blocks of 3 transitions, the last one shorter
        t = np.arange(start, min(start + 3, steps), dtype=np.float32)
        buffer.extend({"obs": t[:, None], "action": t[:, None], "reward": t, "cost": t, "next_obs": t[:, None],
                       "not_done": t})  # fmt: skip
    slots, stored_at = buffer_steps(buffer.size, buffer.cursor, capacity, steps)
    np.testing.assert_array_equal(buffer.data["reward"][torch.from_numpy(slots)].numpy(), stored_at)
    assert stored_at[-1] == steps - 1 and len(stored_at) == min(capacity, steps)


def test_buffer_steps_refuses_a_state_that_cannot_be():
    with pytest.raises(ValueError, match="does not fit capacity 10 at step 5"):
        buffer_steps(8, 0, 10, 5)


def test_bucket_rows_are_the_means_of_their_spans():
    steps = np.arange(3, 13)
    q = np.array([1.0, 2, 3, 4, 5, 6, 7, 8, 9, 10])
    cost = np.array([1.0, 1, 0, 0, 0, 0, 0, 1, 0, 0])
    rows = bucket_rows(steps, q, cost, 5)
    assert [(r["first_step"], r["end_step"], r["states"]) for r in rows] == [(3, 5, 2), (5, 10, 5), (10, 13, 3)]
    assert [r["estimate"] for r in rows] == pytest.approx([1.5, 5.0, 9.0])
    assert [r["share_of_estimate"] for r in rows] == pytest.approx([3 / 55, 25 / 55, 27 / 55])
    assert [r["cost_share"] for r in rows] == pytest.approx([1.0, 0.0, 1 / 3])


def test_violation_shares_match_the_episode_log(tiny_run):
    rows, _, _ = estimate_by_age(tiny_run, bucket=EPISODE)
    costs = [cost for _, _, cost in read_training(tiny_run)]  # one per EPISODE steps: its violating steps
    kept = costs[-len(rows) :]  # the buffer holds the last 150 steps: episodes 2-4
    assert [r["first_step"] for r in rows] == [50, 100, 150] and all(r["states"] == EPISODE for r in rows)
    assert [r["cost_share"] * EPISODE for r in rows] == pytest.approx(kept)
    assert sum(kept) > 0  # the check compared something


def test_estimate_is_the_target_cost_critics(tiny_run, tmp_path, capsys):
    """Target cost critics set to 20 everywhere (the online ones and the reward's untouched): every
    row's estimate is 20, above d = 10, so the cost branch."""
    state = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    output = state["learner"]["nets"]["target_critics"]
    output["net.output.weight"][2:] = 0.0  # members (objective, twin): 2 and 3 are the cost's twins
    output["net.output.bias"][2:] = 20.0
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text((tiny_run / "config.json").read_text())
    torch.save(state, run_dir / "checkpoint.pt")
    rows, estimate, budget = estimate_by_age(run_dir, bucket=EPISODE)
    assert estimate == pytest.approx(20.0) and budget == pytest.approx(10.0)
    assert [r["estimate"] for r in rows] == pytest.approx([20.0] * 3)
    out = tmp_path / "new" / "rows.csv"  # its folder is created
    assert main(["crpo-estimate", str(run_dir), "--bucket", str(EPISODE), "--out", str(out)]) == 0
    assert "20.00 (d = 10: the cost branch)" in capsys.readouterr().out
    with open(out, newline="") as f:
        written = list(csv.DictReader(f))
    assert [float(r["estimate"]) for r in written] == pytest.approx([20.0] * 3)
    assert sum(float(r["share_of_estimate"]) for r in written) == pytest.approx(1.0)


def test_bad_bucket_is_refused_by_name(tiny_run, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["crpo-estimate", str(tiny_run), "--bucket", "0"])
    assert exit_info.value.code == 2
    assert "bucket must be a positive number of steps, got 0" in capsys.readouterr().err


def test_an_unconstrained_run_is_refused(tiny_run, tmp_path):
    config = json.loads((tiny_run / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps(config | {"algo": "mpo"}))
    (tmp_path / "checkpoint.pt").symlink_to(tiny_run / "checkpoint.pt")
    with pytest.raises(ValueError, match="algorithm 'mpo' has no CRPO constraint to estimate"):
        estimate_by_age(tmp_path)


@pytest.mark.parametrize("name", ["episodes.csv", "config.json", "blocks.csv", "checkpoint.pt"])
def test_out_never_writes_over_a_runs_own_files(tiny_run, name, capsys):
    before = (tiny_run / name).read_bytes()
    for extra in ([], ["--force"]):  # not even when forced
        with pytest.raises(SystemExit) as exit_info:
            main(["crpo-estimate", str(tiny_run), "--out", str(tiny_run / name), *extra])
        assert exit_info.value.code == 2
        assert f"is a file of the run directory {tiny_run.resolve()}" in capsys.readouterr().err
    assert (tiny_run / name).read_bytes() == before


def test_out_replaces_an_existing_file_only_when_forced_and_keeps_the_old_one(tiny_run, tmp_path, capsys):
    out = tmp_path / "rows.csv"
    out.write_text("an earlier result\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["crpo-estimate", str(tiny_run), "--out", str(out)])
    assert exit_info.value.code == 2 and "exists; nothing was written: --force" in capsys.readouterr().err
    assert out.read_text() == "an earlier result\n"
    assert main(["crpo-estimate", str(tiny_run), "--out", str(out), "--force"]) == 0
    assert out.read_text().startswith("first_step,")
    (kept,) = tmp_path.glob("rows.csv.previous-*")
    assert kept.read_text() == "an earlier result\n"
