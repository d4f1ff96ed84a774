"""Pretraining end to end: a few steps lower the loss; the CLI run folder; resume; DDP on 2 CPU processes."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from pretrain.config import PretrainConfig
from pretrain.data import MapDataset
from pretrain.module import PretrainModule
from pretrain_scene import write_dataset
from snapseg.cli import main
from snapseg.model import NeuralMapper

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("pt") / "ds")


@pytest.mark.slow
def test_a_few_steps_lower_the_loss(dataset):
    torch.manual_seed(0)
    cfg = PretrainConfig.preset("tiny", lr=3e-3)
    module = PretrainModule(cfg)
    ds = MapDataset(dataset, "train", cfg, train=False)  # fixed views and heights
    examples = [ds[i] for i in range(2)]
    opt = torch.optim.Adam(module.parameters(), lr=cfg.lr)

    def loss_now() -> float:
        with torch.no_grad():
            g = torch.Generator().manual_seed(0)
            return sum(float(module.objective(module.mapper, ex, train=False, generator=g)[0]) for ex in examples)

    before = loss_now()
    for step in range(12):
        loss = sum(module.objective(module.mapper, ex, train=True)[0] for ex in examples)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss_now() < before - 0.3


@pytest.mark.slow
def test_cli_run_folder_and_resume(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["pretrain", "--data", str(dataset), "--out", str(run), "--preset", "tiny", "--max-steps", "3",
            "--val-every", "2"]
    assert main(args) == 0
    for name in ("mapper.json", "mapper.safetensors", "last/mapper.json", "pretrain.json", "logs/version_0/metrics.csv",
                 "checkpoints/last.ckpt"):
        assert (run / name).is_file(), name
    assert list((run / "tensorboard").glob("events.*"))
    header = (run / "logs" / "version_0" / "metrics.csv").read_text().splitlines()[0]
    assert "train/loss" in header and "val/recall_2m_5deg" in header and "train/temperature" in header
    mapper = NeuralMapper.load(run)
    assert mapper.config == PretrainConfig.preset("tiny").mapper
    # a changed config is refused; the same config resumes from last.ckpt (already finished here)
    assert main(args[:-4] + ["--max-steps", "5", "--val-every", "2"]) == 2
    assert "another config" in capsys.readouterr().err
    assert main(args) == 0
    assert (run / "logs" / "version_1").is_dir()


DDP_SCRIPT = """
import hashlib, sys
from pathlib import Path
import lightning as L
import torch
from pretrain.cli import train
from pretrain.config import PretrainConfig

class Digest(L.Callback):
    def on_train_end(self, trainer, module):
        h = hashlib.sha256()
        for k, v in sorted(module.state_dict().items()):
            h.update(k.encode()); h.update(v.detach().cpu().contiguous().numpy().tobytes())
        Path(sys.argv[2], f"rank{trainer.global_rank}.txt").write_text(h.hexdigest())

cfg = PretrainConfig.preset("tiny", max_steps=2, val_every_steps=100)
train(Path(sys.argv[1]), Path(sys.argv[2]) / "run", cfg, devices=2, strategy="ddp", accelerator="cpu",
      callbacks=[Digest()], progress=False)
"""


@pytest.mark.slow
def test_ddp_two_cpu_processes_agree_on_the_weights(dataset, tmp_path):
    script = tmp_path / "ddp_run.py"
    script.write_text(textwrap.dedent(DDP_SCRIPT))
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, str(script), str(dataset), str(tmp_path)], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    d0, d1 = (tmp_path / "rank0.txt").read_text(), (tmp_path / "rank1.txt").read_text()
    assert d0 == d1
    assert (tmp_path / "run" / "mapper.safetensors").is_file()
