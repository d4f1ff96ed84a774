"""The training stages' bar: its text, and the steps a time budget leaves."""

from types import SimpleNamespace

from lightning.pytorch.callbacks import Timer

from snapseg.infra import stage_bar
from snapseg.infra.stage_bar import StageBar, bar_text


def test_text_puts_the_chance_level_beside_its_loss():
    text = bar_text({"val/loss": 13.2, "val/loss_chance": 14.98, "train/objective": 13.91234, "x/loss_chance": 1.0})
    # a chance level without its loss is shown as it is
    assert text == "train/objective 13.91, val/loss 13.2 (chance 14.98), x/loss_chance 1"


class _Timer(Timer):
    def __init__(self, left_s: float):
        super().__init__(duration={"seconds": 600})
        self.left_s = left_s

    def time_remaining(self, stage="train"):
        return self.left_s


def test_expected_steps_under_a_time_budget(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(stage_bar.time, "monotonic", lambda: now[0])
    cb = StageBar("run")
    cb._t0, cb._step0 = 100.0, 10  # resumed at step 10
    trainer = SimpleNamespace(max_steps=100_000, global_step=10, callbacks=[_Timer(300.0)])
    assert cb.expected_steps(trainer) == 100_000  # no rate measured yet
    now[0], trainer.global_step = 160.0, 70  # 60 steps in 60 s, 300 s left: 300 more steps
    assert cb.expected_steps(trainer) == 370
    trainer.max_steps = 200  # the step budget ends it first
    assert cb.expected_steps(trainer) == 200
    trainer.callbacks = []  # no time budget
    assert cb.expected_steps(trainer) == 200
