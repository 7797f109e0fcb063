"""The training loop every stage shares: data-parallel over processes, resumable, with progress.

Scale-out is torch's DistributedDataParallel under `torchrun` (gloo on CPU, nccl on GPU); one
process without torchrun is the same loop with a world of one. BatchNorm statistics are those of
the global batch on every rank, as PPGeo trains (SyncBatchNorm): torch's SyncBatchNorm on GPU,
`GlobalBatchNorm2d` on CPU, where torch's has no kernel. The sampler hands each global batch to
the ranks in contiguous slices, so N processes with B/N samples each see what one process with B
sees: the same loss and, up to float summation order, the same weights.

Optimiser and schedule are PPGeo's: AdamW (lr 1e-4, weight decay 1e-4) with a triangular cyclic
learning rate from 1e-6 to the lr, rising over `lr_cycle_steps`.

The output folder holds
  state.pt          everything needed to resume (weights, optimiser, schedule, step), written
                    every `save_every` steps and at the end, atomically
  <stage>.ckpt      the checkpoint in the official layout, for `python -m ppgeo_export`; the
                    last one's BatchNorm statistics are recomputed on clean inputs with the final
                    weights (`recalibrate_batchnorm`), the ones eval mode deploys
  losses.jsonl      one line per step: loss, the stage's metrics, learning rate, seconds
  loss.png          the loss curve
  config.json       the run's configuration; a resume with a different one is refused
  done.json         written after the last checkpoints: the step they are of and what they hold
Running the same command again resumes from state.pt, and the run continues exactly as if it had
not stopped: sample order and augmentation depend only on (seed, epoch, index). Run again once it
has finished, it leaves the checkpoints as they are (delete done.json to write them again).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass

import torch
import torch.distributed as dist
from torch import nn


class TrainError(Exception):
    """A run that cannot start or resume, with a message saying what to do."""


@dataclass
class TrainConfig:
    stage: str
    epochs: int = 1
    max_steps: int | None = None     # stop early (the schedule still counts epochs)
    batch_size: int = 8              # global: split over the ranks
    lr: float = 1e-4
    weight_decay: float = 1e-4
    lr_cycle_steps: int = 2000       # PPGeo's step_size_up
    seed: int = 0
    workers: int = 0                 # data-loading processes per rank
    save_every: int = 100
    log_every_s: float = 30.0
    batchnorm_batches: int = 50      # global batches of clean inputs BatchNorm is recalibrated on


# ---- distributed --------------------------------------------------------------------------------

@dataclass
class World:
    rank: int
    size: int
    device: torch.device


def init_world(device: str = "auto") -> World:
    """torchrun's world (RANK, WORLD_SIZE, LOCAL_RANK) or a world of one."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(f"cuda:{local}" if device == "cuda" else device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return World(rank, size, dev)


class _SumOverRanks(torch.autograd.Function):
    """All-reduce (sum) whose gradient is the all-reduced gradient: every rank's loss depends on
    every rank's contribution to the sum."""

    @staticmethod
    def forward(ctx, x):
        x = x.clone()
        dist.all_reduce(x)
        return x

    @staticmethod
    def backward(ctx, grad):
        grad = grad.clone()
        dist.all_reduce(grad)
        return grad


class GlobalBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics are the global batch's over every rank (the
    differentiable all-reduce carries the gradient of the statistics back to each rank). The
    state dict is BatchNorm2d's. In a world of one it is BatchNorm2d with the same arithmetic as
    in a larger world."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return super().forward(x)
        c = x.shape[1]
        count = torch.tensor([x.numel() / c], dtype=x.dtype, device=x.device)
        stats = torch.cat([x.sum((0, 2, 3)), (x * x).sum((0, 2, 3)), count])
        if dist.is_initialized():
            stats = _SumOverRanks.apply(stats)
        n = stats[-1]
        mean = stats[:c] / n
        var = stats[c:2 * c] / n - mean * mean
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            # momentum None: the cumulative average over the batches seen, as BatchNorm2d's.
            m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            self.running_mean.mul_(1 - m).add_(m * mean.detach())
            self.running_var.mul_(1 - m).add_(m * var.detach() * n / (n - 1))
        scale = self.weight * torch.rsqrt(var + self.eps)
        return x * scale[None, :, None, None] + (self.bias - mean * scale)[None, :, None, None]


def synchronise_batchnorm(module: nn.Module, device: torch.device) -> nn.Module:
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    for name, child in module.named_children():
        if type(child) is nn.BatchNorm2d:
            bn = GlobalBatchNorm2d(child.num_features, child.eps, child.momentum)
            bn.load_state_dict(child.state_dict())
            bn.train(child.training)
            setattr(module, name, bn)
        else:
            synchronise_batchnorm(child, device)
    return module


def global_batches(n: int, batch: int, epoch: int, seed: int) -> list[list[int]]:
    """The epoch's shuffled global batches (the last partial one dropped)."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 7919 + epoch)).tolist()
    return [order[i:i + batch] for i in range(0, n - batch + 1, batch)]


def rank_slice(batch: list[int], world: World) -> list[int]:
    per = len(batch) // world.size
    return batch[world.rank * per:(world.rank + 1) * per]


def recalibrate_batchnorm(job: nn.Module, trainable: nn.Module, dataset, cfg: TrainConfig, world: World) -> int:
    """Recompute the running statistics of `trainable`'s BatchNorm layers as their plain average
    over the first `cfg.batchnorm_batches` global batches of epoch 0, with augmentation off; the
    number of batches used.

    Why: the deployed networks run in eval mode on clean camera frames, with these statistics.
    Training leaves an exponential average (momentum 0.1) of statistics of augmented inputs under
    weights that kept changing, and PoseNet's intrinsics heads read features normalised with them:
    in eval mode they gave other intrinsics than in training mode. Recomputed with the final
    weights on clean inputs, eval mode normalises as training mode did (PreciseBN)."""
    job.train()  # a frozen part stays in eval mode: its statistics are not touched
    layers = [m for m in trainable.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.training]
    batches = global_batches(len(dataset), cfg.batch_size, 0, cfg.seed)[:cfg.batchnorm_batches]
    if not layers or not batches:
        return 0
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None
    augment, dataset.augment = dataset.augment, False
    try:
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=[rank_slice(b, world) for b in batches],
                                             num_workers=cfg.workers)
        with torch.no_grad():
            for batch in loader:
                job(_to(batch, world.device))
    finally:
        dataset.augment = augment
        for m, momentum in zip(layers, momenta):
            m.momentum = momentum
    return len(batches)


# ---- the loop -----------------------------------------------------------------------------------

def _atomic_save(obj, path: str) -> None:
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _duration(s: float) -> str:
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _scalar(v) -> float:
    return float(v.detach()) if isinstance(v, torch.Tensor) else float(v)


def _mean_over_ranks(values: dict, world: World) -> dict:
    if world.size == 1:
        return {k: _scalar(v) for k, v in values.items()}
    t = torch.tensor([_scalar(v) for v in values.values()], dtype=torch.float64, device=world.device)
    dist.all_reduce(t)
    return {k: float(x) / world.size for k, x in zip(values, t.cpu())}


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def train(job: nn.Module, dataset, cfg: TrainConfig, out: str, world: World, meta: dict,
          log=lambda s: print(s, file=sys.stderr, flush=True)) -> dict:
    """Train `job` (a module whose forward(batch) returns (loss, metrics), with trainable() and
    checkpoints(meta)) on `dataset`; returns the last step's losses."""
    if cfg.batch_size % world.size:
        raise TrainError(f"the global batch ({cfg.batch_size}) must divide over the {world.size} processes")
    if len(dataset) < cfg.batch_size:
        raise TrainError(f"{len(dataset)} samples are fewer than one batch of {cfg.batch_size}")
    os.makedirs(out, exist_ok=True)
    is_main = world.rank == 0
    config_path, state_path = os.path.join(out, "config.json"), os.path.join(out, "state.pt")
    config = {"train": asdict(cfg), "samples": len(dataset), **meta}
    # What a resumed run must share with the one it continues.
    for_resume = {**{k: v for k, v in config["train"].items()
                     if k not in ("max_steps", "save_every", "log_every_s", "workers", "batchnorm_batches")},
                  **meta}

    torch.manual_seed(cfg.seed)
    trainable = synchronise_batchnorm(job.trainable(), world.device)
    job.to(world.device)
    params = [p for p in trainable.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    schedule = torch.optim.lr_scheduler.CyclicLR(optimiser, base_lr=1e-6, max_lr=cfg.lr,
                                                 step_size_up=cfg.lr_cycle_steps, cycle_momentum=False)
    steps_per_epoch = len(dataset) // cfg.batch_size
    total = cfg.epochs * steps_per_epoch
    stop = min(total, cfg.max_steps) if cfg.max_steps else total

    step = _resume(state_path, {"config": for_resume, "samples": len(dataset)},
                   trainable, optimiser, schedule)
    done_path = os.path.join(out, "done.json")
    done = {"step": stop, "batchnorm_batches": cfg.batchnorm_batches}
    if step >= stop and _finished(done_path, done, out):
        if is_main:
            log(f"{cfg.stage}: {out} finished at step {step}; its checkpoints stand "
                f"(delete {done_path} to write them again)")
        rows = read_losses(os.path.join(out, "losses.jsonl"))
        return {k: v for k, v in rows[-1].items() if k not in ("step", "epoch", "lr", "s")} if rows else {}
    if step and is_main:
        log(f"{cfg.stage}: resuming {out} at step {step}/{total}")
    if is_main:
        with open(config_path, "w") as f:
            json.dump(config, f, indent=1)
        _truncate_losses(os.path.join(out, "losses.jsonl"), step)
    model = job
    if world.size > 1:
        model = nn.parallel.DistributedDataParallel(
            job, device_ids=[world.device.index] if world.device.type == "cuda" else None)

    def save(last: bool = False):
        if is_main:
            _atomic_save({"model": trainable.state_dict(), "optimiser": optimiser.state_dict(),
                          "schedule": schedule.state_dict(), "step": step, "config": for_resume,
                          "samples": len(dataset)}, state_path)
        # The last checkpoints carry BatchNorm statistics recomputed with the final weights (every
        # rank takes part: the statistics are the global batch's); state.pt keeps training's.
        batchnorm = "running averages of training"
        if last and cfg.batchnorm_batches > 0:
            t = time.monotonic()
            n = recalibrate_batchnorm(job, trainable, dataset, cfg, world)
            if n:
                batchnorm = f"recalibrated on {n} clean batches"
                if is_main:
                    log(f"{cfg.stage}: BatchNorm statistics recalibrated on {n} clean batches "
                        f"({time.monotonic() - t:.0f} s)")
        if not is_main:
            return
        if last and os.path.exists(done_path):
            os.remove(done_path)
        written = job.checkpoints({**meta, "step": step, "steps": total, "batchnorm": batchnorm})
        for name, obj in written.items():
            _atomic_save(obj, os.path.join(out, name))
        plot_losses(os.path.join(out, "losses.jsonl"), os.path.join(out, "loss.png"), cfg.stage)
        if last:
            with open(done_path + ".tmp", "w") as f:
                json.dump({**done, "step": step, "checkpoints": sorted(written)}, f)
            os.replace(done_path + ".tmp", done_path)

    model.train()
    t0, t_log, steps_timed, last = time.monotonic(), time.monotonic(), 0, {}
    losses_file = open(os.path.join(out, "losses.jsonl"), "a") if is_main else None
    while step < stop:
        epoch = step // steps_per_epoch
        dataset.epoch = epoch
        batches = global_batches(len(dataset), cfg.batch_size, epoch, cfg.seed)[step % steps_per_epoch:]
        loader = torch.utils.data.DataLoader(dataset, batch_sampler=[rank_slice(b, world) for b in batches],
                                             num_workers=cfg.workers)
        for batch in loader:
            t_step = time.monotonic()
            if hasattr(job, "set_step"):  # a loss with a schedule of its own (coarse-to-fine)
                job.set_step(step)
            loss, metrics = model(_to(batch, world.device))
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            lr = schedule.get_last_lr()[0]
            schedule.step()
            step += 1
            steps_timed += 1
            last = _mean_over_ranks({"loss": loss, **metrics}, world)
            if not math.isfinite(last["loss"]):
                raise TrainError(f"{cfg.stage}: the loss is {last['loss']} at step {step}; the last good "
                                 f"weights are in {state_path}: lower --lr or check the data")
            if is_main:
                losses_file.write(json.dumps({"step": step, "epoch": epoch, "lr": lr, **last,
                                              "s": round(time.monotonic() - t_step, 3)}) + "\n")
                losses_file.flush()
                now = time.monotonic()
                if now - t_log >= cfg.log_every_s or step == stop or step == 1:
                    per = (now - t0) / steps_timed
                    log(f"{cfg.stage} step {step}/{stop} epoch {epoch + 1}/{cfg.epochs} loss {last['loss']:.4f} "
                        f"lr {lr:.1e} {per:.2f} s/step ETA {_duration(per * (stop - step))}")
                    t_log = now
            if step >= stop:
                break
            if step % cfg.save_every == 0:
                save()
    if losses_file:
        losses_file.close()
    save(last=True)  # also for a resumed run that had finished: its checkpoints are written again
    return last


def _resume(state_path: str, key: dict, model: nn.Module, optimiser, schedule) -> int:
    """Load state.pt where there is one, if it was written by the same run; the step it reached."""
    if not os.path.isfile(state_path):
        return 0
    state = torch.load(state_path, map_location="cpu", weights_only=True)
    if any(state.get(k) != v for k, v in key.items()):
        raise TrainError(f"{os.path.dirname(state_path)} holds a run with another configuration or data "
                         f"({state['config']}, {state.get('samples')} samples); give another --out "
                         f"or delete {state_path} to start over")
    model.load_state_dict(state["model"])
    optimiser.load_state_dict(state["optimiser"])
    schedule.load_state_dict(state["schedule"])
    return state["step"]


def _finished(done_path: str, done: dict, out: str) -> bool:
    """Whether done.json says the last checkpoints of this run, at this step, are all written."""
    try:
        with open(done_path) as f:
            recorded = json.load(f)
    except (OSError, ValueError):
        return False
    names = recorded.pop("checkpoints", None)
    return recorded == done and bool(names) and all(os.path.isfile(os.path.join(out, n)) for n in names)


def _truncate_losses(path: str, step: int) -> None:
    """Drop lines past the resumed step (written after the last state.pt)."""
    if not os.path.isfile(path):
        return
    with open(path) as f:
        rows = [line for line in f if line.strip() and json.loads(line)["step"] <= step]
    with open(path, "w") as f:
        f.writelines(rows)


def read_losses(path: str) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_losses(path: str, png: str, title: str) -> None:
    """The loss per step, its running mean, and the learning rate."""
    rows = read_losses(path) if os.path.isfile(path) else []
    if not rows:
        return
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [r["step"] for r in rows]
    loss = [r["loss"] for r in rows]
    k = max(1, len(loss) // 20)
    smooth = [sum(loss[max(0, i - k + 1):i + 1]) / len(loss[max(0, i - k + 1):i + 1]) for i in range(len(loss))]
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(steps, loss, lw=0.6, alpha=0.4, label="loss")
    ax.plot(steps, smooth, lw=1.5, label=f"mean of {k}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"{title}: {len(rows)} steps")
    ax.legend(loc="upper right")
    lr = ax.twinx()
    lr.plot(steps, [r["lr"] for r in rows], color="grey", lw=0.8, ls=":")
    lr.set_ylabel("learning rate", color="grey")
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
