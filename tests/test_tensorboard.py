"""``ramu train --tensorboard``: the events, read back with TensorBoard's own reader, hold exactly the
CSVs' values (also after a kill and resume); opt-in only; the flag, the study setting, old configs."""

from __future__ import annotations

import csv
import dataclasses
import json
from collections import defaultdict
from types import SimpleNamespace

import numpy as np
import pytest
from test_deep_train import ContextualBandit, Killed

from deep import config
from deep.cli import main
from deep.run import board
from deep.run.train import RunConfig, train
from deep.studies.study import parse_study
from deep.studies.sweep import train_and_evaluate

pytest.importorskip("tensorboard")  # a test dependency (pyproject's [test] extra); never absent in CI
from tensorboard.backend.event_processing.event_accumulator import SCALARS, EventAccumulator  # noqa: E402

CONFIG = RunConfig("cartpole_swingup", algo="safe", steps=400, initial_steps=100, block=100, checkpoint_every=200,
                   hidden=16, batch_size=16, action_samples=4, threads=1, tensorboard=True)  # fmt: skip


def events(run_dir) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of every scalar event under run_dir/tensorboard, in file order."""
    accumulator = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={SCALARS: 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def csv_scalars(run_dir) -> dict[str, list[tuple[int, float]]]:
    """The same from the CSVs: every non-empty cell but ``step``, as float32 (TensorBoard's type)."""
    out = defaultdict(list)
    for prefix, name in (("episode", "episodes.csv"), ("block", "blocks.csv")):
        with open(run_dir / name, newline="") as f:
            for row in csv.DictReader(f):
                for column, value in row.items():
                    if column != "step" and value != "":
                        out[f"{prefix}/{column}"].append((int(row["step"]), float(np.float32(value))))
    return dict(out)


def test_events_equal_the_csvs_after_a_kill_and_resume(tmp_path):
    def kill(step):
        if step == 300:  # checkpoint at 200; block 300's rows and events are written, then it dies
            raise Killed

    with pytest.raises(Killed):
        train(CONFIG, tmp_path, on_block=kill, progress=False, env=ContextualBandit())
    assert max(s for s, _ in events(tmp_path)["block/updates"]) == 300
    train(CONFIG, tmp_path, resume=True, progress=False, env=ContextualBandit())
    got, expected = events(tmp_path), csv_scalars(tmp_path)
    assert got == expected  # same tags, steps (no duplicates from the killed block) and values
    assert {"episode/reward", "episode/cost", "block/critic_loss", "block/cost_branch"} <= set(got)
    assert [s for s, _ in got["block/updates"]] == [100, 200, 300, 400]
    assert len(got["episode/reward"]) == 400  # one-step bandit episodes
    assert [s for s, _ in got["block/critic_loss"]] == [200, 300, 400]  # the initial block has no updates


def test_tensorboard_is_opt_in(tmp_path):
    train(dataclasses.replace(CONFIG, steps=200, tensorboard=False), tmp_path, progress=False, env=ContextualBandit())
    assert not (tmp_path / board.BOARD_DIR).exists()
    assert json.loads((tmp_path / "config.json").read_text())["tensorboard"] is False


def test_resume_old_configs_and_missing_package(tmp_path, monkeypatch, capsys):
    seen = {}
    monkeypatch.setattr("deep.run.train.train",
                        lambda configs, run_dirs, **kw: seen.setdefault("config", configs[0]) and SimpleNamespace(failures={}))
    # (the flag itself: tests/test_deep_train.py::test_train_flags_reach_the_config)
    # a config.json from before the option loads (off); --resume --tensorboard turns it on
    old = tmp_path / "old"
    old.mkdir()
    (old / "config.json").write_text(json.dumps({"task": "cartpole_swingup", "algo": "safe", "steps": 10}))
    (old / "checkpoint.pt").write_bytes(b"")
    assert RunConfig.load(old).tensorboard is False
    assert main(["train", "--resume", str(old), "--tensorboard", "--no-progress"]) == 0
    assert seen.pop("config").tensorboard is True
    # without the package: a clear error naming the extra
    monkeypatch.setattr(config, "tensorboard_available", lambda: False)
    with pytest.raises(ValueError, match=r"pip install 'ramu\[tensorboard\]'"):
        CONFIG.validate()
    with pytest.raises(SystemExit) as exit_info:
        main(["train", "cartpole_swingup", "--tensorboard", "--out", str(tmp_path / "c"), "--no-progress"])
    assert exit_info.value.code == 2 and "ramu[tensorboard]" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_study_setting_reaches_every_run(tmp_path, monkeypatch):
    study = parse_study({"tasks": ["cartpole_swingup"], "algos": ["safe", "ramu"], "seeds": 1, "steps": 10,
                         "train": {"tensorboard": True, "precision": "bf16"}})  # fmt: skip
    seen = []
    monkeypatch.setattr("deep.run.train.train", lambda configs, run_dirs, **kw: seen.extend(configs) or SimpleNamespace(failures={}))
    monkeypatch.setattr("deep.run.evaluate.evaluate", lambda *a, **kw: None)
    for spec in study.runs():
        train_and_evaluate([spec], [tmp_path / spec.run_id], False)
    assert [c.tensorboard for c in seen] == [True, True]
    assert [c.precision for c in seen] == ["bf16", "bf16"]  # any RunConfig field, e.g. --precision
