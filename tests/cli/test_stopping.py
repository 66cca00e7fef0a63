"""A training stopped early (a time limit, SIGTERM, Ctrl-C) keeps its checkpoint and says so; an
ablation whose training stopped goes no further (no half-trained variant evaluated)."""

import argparse
import os
import signal

import numpy as np
import pytest

from tactful_jax import checkpoints
from tactful_jax.cli import ablate, learn


def test_a_stop_comes_from_its_time_limit_or_a_signal_and_gives_the_signal_back():
    for none in (None, 0.0):
        with learn._Stop(none) as stop:
            assert stop.reason() is None
    with learn._Stop(1e-9) as stop:
        assert stop.reason() == "--max-minutes 1e-09"
    before = signal.getsignal(signal.SIGTERM)
    with learn._Stop(60.0) as stop:
        assert signal.getsignal(signal.SIGTERM) != before
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.reason() == "SIGTERM"  # the update under way finishes; the loop stops after it
        with pytest.raises(KeyboardInterrupt):  # a second signal stops at once
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) == before
    with pytest.raises(ValueError, match=r"--max-minutes must be >= 0 \(0: no limit\), got -1"):
        learn._Stop(-1.0)


def _args(tmp_path):
    return argparse.Namespace(config="experiment_smoke", set="", devices=1, out=str(tmp_path))


def test_an_ablation_stops_where_its_training_stopped_and_not_after_its_time_limit(tmp_path, monkeypatch):
    calls = []

    def fake_train(args, reach=1):  # a training that saved update `reach` (of the smoke config's 4)
        calls.append(args)
        checkpoints.save(args.out, reach, {"w": np.zeros(2)})
        return 0 if reach == 4 else learn.STOPPED

    monkeypatch.setattr(learn, "cmd_train", fake_train)
    rl = [v for v in ablate.variants("main") if v.name == "rl_no_bc"]
    with pytest.raises(ablate.Stopped, match=r"training of rl_no_bc .* stopped before update 4"):
        ablate._prepare(_args(tmp_path), tmp_path, rl, deadline=1e18)
    assert len(calls) == 1 and 0 < calls[0].max_minutes < 1e18 and not calls[0].resume
    with pytest.raises(ablate.Stopped, match="time limit was reached before the training of rl_no_bc"):
        ablate._prepare(_args(tmp_path), tmp_path, rl, deadline=0.0)
    assert len(calls) == 1  # nothing started after the deadline
    monkeypatch.setattr(learn, "cmd_train", lambda args: fake_train(args, reach=4))
    where = ablate._prepare(_args(tmp_path), tmp_path, rl)
    assert where == {"rl_no_bc": str(tmp_path / "rl_no_bc")}
    assert calls[-1].resume and calls[-1].max_minutes == 0.0  # no limit; the stopped run went on from its checkpoint
    assert ablate._prepare(_args(tmp_path), tmp_path, rl) == where and len(calls) == 2  # done: not trained again


def test_a_stopped_ablation_exits_3_saying_so_and_writes_no_tables(tmp_path, monkeypatch, capsys):
    from tactful_jax.cli.main import main

    def stopped(*a, **k):
        raise ablate.Stopped("the training of ours stopped before update 4")

    monkeypatch.setattr(ablate, "_prepare", stopped)
    assert main(["ablate", "--out", str(tmp_path), "--max-minutes", "5"]) == learn.STOPPED == 3
    assert "[ablate] the training of ours stopped before update 4" in capsys.readouterr().err
    assert not list(tmp_path.glob("table_*")) and not (tmp_path / "ablation.json").exists()
