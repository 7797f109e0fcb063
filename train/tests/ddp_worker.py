"""Trains stage 1 a few steps on the given frames, then writes this rank's weights to
OUT/rank<R>.pt: run alone or under torchrun by test_engine.py."""
import os
import sys

import torch

from ppgeo_train.data import Triplets, load_sequences
from ppgeo_train.engine import TrainConfig, init_world, train
from ppgeo_train.stage1 import Stage1

data, out, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
world = init_world("cpu")
torch.set_num_threads(1)
torch.manual_seed(0)
job = Stage1()
dataset = Triplets(load_sequences(data), (64, 128), augment=True, seed=0)
cfg = TrainConfig(stage="stage1", epochs=10, max_steps=steps, batch_size=4, lr_cycle_steps=2, log_every_s=0)
train(job, dataset, cfg, out, world, {"test": "ddp"})
torch.save(job.state_dict(), os.path.join(out, f"rank{world.rank}.pt"))
