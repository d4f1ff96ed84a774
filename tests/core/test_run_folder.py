"""How a run folder is reused (:mod:`snapseg.infra.run_lifecycle`), through the pretraining run's policy
(fresh, resumed, refused, or resumed from a fallback checkpoint) and the fine-tuning run's (another identity
trains afresh)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from finetune.training import FinetuneLifecycle
from pretrain.config import PretrainConfig
from pretrain.train import PretrainLifecycle
from snapseg.data.outputs import FinetuneRun, PretrainRun
from snapseg.infra.checkpoints import AtomicCheckpointIO, read_checkpoint
from snapseg.infra.errors import InputError

CFG = PretrainConfig.preset("tiny")
BY_PRODUCTS = [p.name for p in PretrainRun(Path("run")).by_products]


def plan_resume(run, cfg, fallback: bool = False):
    return PretrainLifecycle(PretrainRun(run), cfg, fallback).plan()


def prepare(run, plan) -> None:
    PretrainLifecycle(PretrainRun(run), CFG).prepare(plan)


def _ckpt(path, step: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    AtomicCheckpointIO().save_checkpoint(
        {"state_dict": {"w": torch.full((3,), float(step))}, "global_step": step}, path
    )


def _started(run, cfg=CFG, step: int = 4):
    run.mkdir(exist_ok=True)
    (run / "pretrain.json").write_text(cfg.to_json())
    _ckpt(run / "checkpoints" / "last.ckpt", step)
    return run


def test_an_empty_folder_starts_afresh(tmp_path):
    plan = plan_resume(tmp_path / "new", CFG)
    assert plan.checkpoint is None and plan.notes == []


def test_a_folder_without_a_checkpoint_is_not_started_whatever_its_config(tmp_path):
    """An attempt that died before its first checkpoint left its config (another one), logs and a stray
    temporary: the next run starts afresh, removes exactly those by-products and keeps the user's file."""
    run = tmp_path / "run"
    (run / "logs" / "version_0").mkdir(parents=True)
    (run / "logs" / "version_0" / "metrics.csv").write_text("step\n")
    (run / "pretrain.json").write_text(PretrainConfig.preset("tiny", lr=1.0).to_json())
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / ".last.1234abcd.tmp.ckpt").write_bytes(b"half")
    (run / "my-notes.txt").write_text("keep me")
    plan = plan_resume(run, CFG)
    assert plan.checkpoint is None and "removed" in plan.notes[0] and "pretrain.json" in plan.notes[0]
    prepare(run, plan)
    assert sorted(p.name for p in run.iterdir()) == ["my-notes.txt"]
    assert not any((run / n).exists() for n in BY_PRODUCTS)


def test_a_started_folder_resumes_with_the_same_config(tmp_path):
    run = _started(tmp_path / "run")
    (run / "checkpoints" / ".last.0badf00d.tmp.ckpt").write_bytes(b"half")  # a killed write's leftover
    plan = plan_resume(run, CFG)
    assert plan.checkpoint == run / "checkpoints" / "last.ckpt" and plan.notes == []
    prepare(run, plan)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last.ckpt"]
    assert (run / "pretrain.json").is_file()


@pytest.mark.parametrize("change, key", [({"lr": 1.0}, "lr"), ({"num_poses": 7}, "num_poses"), ({"seed": 3}, "seed")])
def test_a_changed_model_or_objective_key_is_refused_and_named(tmp_path, change, key):
    run = _started(tmp_path / "run")
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    with pytest.raises(InputError, match=key) as err:
        plan_resume(run, PretrainConfig.preset("tiny", **change))
    assert err.value.path == str(run / "pretrain.json")
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


def test_a_changed_mapper_key_is_named_with_its_dotted_path(tmp_path):
    run = _started(tmp_path / "run")
    cfg = replace(CFG, mapper=replace(CFG.mapper, modalities=["aerial"]))
    with pytest.raises(InputError, match=r"mapper\.modalities"):
        plan_resume(run, cfg)


def test_runtime_keys_may_change_on_resume(tmp_path):
    run = _started(tmp_path / "run")
    cfg = PretrainConfig.preset("tiny", max_steps=40, num_workers=2, val_every_steps=5, log_every_steps=3)
    plan = plan_resume(run, cfg)
    assert plan.checkpoint == run / "checkpoints" / "last.ckpt"
    assert "max_steps 20 -> 40" in plan.notes[0] and "num_workers 0 -> 2" in plan.notes[0]


@pytest.mark.parametrize("damage", [b"", b"PK\x03\x04 not a zip", "truncate"])
def test_an_unreadable_last_checkpoint_is_named_and_can_fall_back(tmp_path, damage):
    run = _started(tmp_path / "run", step=6)
    _ckpt(run / "checkpoints" / "best-step=4.ckpt", 4)
    _ckpt(run / "checkpoints" / "best-step=2.ckpt", 2)
    last = run / "checkpoints" / "last.ckpt"
    data = last.read_bytes()
    last.write_bytes(data[: len(data) // 2] if damage == "truncate" else damage)
    with pytest.raises(InputError, match="unreadable checkpoint") as err:
        plan_resume(run, CFG)
    assert err.value.path == str(last) and "--fallback-checkpoint" in str(err.value)
    assert "best-step=4.ckpt (step 4)" in str(err.value)
    plan = plan_resume(run, CFG, fallback=True)
    assert plan.checkpoint == run / "checkpoints" / "best-step=4.ckpt" and "unreadable" in plan.notes[0]
    assert float(read_checkpoint(plan.checkpoint)["state_dict"]["w"][0]) == 4.0


def test_fallback_without_another_readable_checkpoint_starts_afresh(tmp_path):
    run = _started(tmp_path / "run")
    (run / "checkpoints" / "last.ckpt").write_bytes(b"")
    with pytest.raises(InputError, match="start afresh"):
        plan_resume(run, CFG)
    plan = plan_resume(run, CFG, fallback=True)
    assert plan.checkpoint is None
    prepare(run, plan)
    assert list(run.iterdir()) == []


def test_checkpoints_from_a_non_lightning_file_are_refused(tmp_path):
    p = tmp_path / "x.ckpt"
    torch.save({"weights": torch.zeros(2)}, p)
    with pytest.raises(InputError, match="not a Lightning checkpoint"):
        read_checkpoint(p)


def test_a_started_folder_without_its_config_is_refused(tmp_path):
    run = _started(tmp_path / "run")
    (run / "pretrain.json").unlink()
    with pytest.raises(InputError, match="missing"):
        plan_resume(run, CFG)
    (run / "pretrain.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        plan_resume(run, CFG)


# ---------------------------------------------------------------- the fine-tuning policy
IDENTITY = {"options": {"lr": 0.001}, "mapper_digest": "abc"}


def _finetune(run, identity=IDENTITY, fallback: bool = False) -> FinetuneLifecycle:
    lifecycle = FinetuneLifecycle(FinetuneRun(run), fallback)
    lifecycle.identity = identity
    return lifecycle


def _finetune_started(run):
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "run.json").write_text(json.dumps(IDENTITY))
    _ckpt(run / "checkpoints" / "last.ckpt", 3)
    (run / "logs").mkdir()
    (run / "features").mkdir()
    return run


def test_a_finetune_run_of_the_same_identity_resumes(tmp_path):
    run = _finetune_started(tmp_path / "ft")
    plan = _finetune(run).plan()
    assert plan.checkpoint == run / "checkpoints" / "last.ckpt" and plan.notes == []


def test_a_finetune_run_of_another_identity_trains_afresh_keeping_its_features(tmp_path, capsys):
    run = _finetune_started(tmp_path / "ft")
    lifecycle = _finetune(run, {**IDENTITY, "mapper_digest": "other"})
    plan = lifecycle.plan()
    assert plan.checkpoint is None
    assert plan.notes == [
        f"{run / 'checkpoints' / 'last.ckpt'} is of other options, mapper or rasters: training afresh"
    ]
    lifecycle.prepare(plan)
    assert capsys.readouterr().out.startswith("note: ")
    assert sorted(p.name for p in run.iterdir()) == ["features"]


def test_an_unreadable_finetune_checkpoint_is_named_or_trained_afresh(tmp_path):
    run = _finetune_started(tmp_path / "ft")
    last = run / "checkpoints" / "last.ckpt"
    last.write_bytes(b"")
    with pytest.raises(InputError, match="rerun with --fallback-checkpoint to train afresh") as err:
        _finetune(run).plan()
    assert err.value.path == str(last)
    plan = _finetune(run, fallback=True).plan()
    assert plan.checkpoint is None and plan.notes == [f"{last} is unreadable: training afresh"]


def test_a_failed_attempt_before_its_first_checkpoint_leaves_no_folder(tmp_path):
    run = tmp_path / "ft"
    lifecycle = _finetune(run)
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "run.json").write_text("{}")
    (run / "logs" / "version_0").mkdir(parents=True)
    lifecycle.discard_if_not_started()
    assert not run.exists()
