"""Training as the original (train_tfdata.py): MSE, Adam (eps 1e-6), batch 8, constant LR, an
exponential moving average of the weights used for validation and saved, the best checkpoint by
validation MAE. Resumable (a `<out>.last.pt` state after every epoch and at the end) and
deterministic for a given seed (the shuffle of epoch e is drawn from seed + e). Both files are
written and read by `inference.checkpoint` (atomic writes; weights_only reads that refuse anything
but our own checkpoints with a `CheckpointError`).

Multi-GPU: run under torchrun, e.g. `torchrun --nproc_per_node 4 -m rig.cli train ... --device
cuda`; each process trains on its DistributedSampler shard with `--batch` samples per step
(DistributedDataParallel, NCCL on CUDA, gloo on CPU); rank 0 validates and writes checkpoints.
Batch norm statistics are per process (no SyncBatchNorm), as a single-GPU run with the same
per-process batch.

TensorBoard (`logdir`, rank 0 only; docs/training.md): `train/loss` and `train/lr` every step,
`train/epoch_loss` and `train/throughput` (samples per second over all processes) per epoch,
`val/mae`, `val/rmae`, `val/pcc`, `val/mse` per validation (the numbers the checkpoint's metrics
hold), all against the global step.
"""

from __future__ import annotations

import copy
import datetime as _dt
import gc
import hashlib
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler, RandomSampler

from inference import checkpoint, models
from inference.checkpoint import FORMAT, STATE_FORMAT, CheckpointError, load_model
from inference.data import ForceDataset, Preprocessing, find_experiments, representation_for, split
from inference.evaluate import metrics as paper_metrics
from inference.evaluate import predict
from inference.sequences import TBPTT, Lanes, SequenceForward, predict_stream

__all__ = ["EMA", "FORMAT", "STATE_FORMAT", "CheckpointError", "TensorBoardUnavailable",
           "TrainConfig", "build_checkpoint", "default_logdir", "load_model", "param_digest",
           "predict", "state_path", "train"]  # fmt: skip

TB_HINT = "pip install 'octforce-rig[tensorboard]'"


class TensorBoardUnavailable(RuntimeError):
    """A logdir was asked for but the tensorboard package (the 'tensorboard' extra) is missing:
    exit status 2, before any data is read."""

    exit_code = 2


class EMA:
    """Shadow weights `s <- d*s + (1-d)*w`, d = min(decay, (1+n)/(10+n)) after n updates (TF's
    ExponentialMovingAverage with num_updates). Float buffers (BN statistics) are averaged too;
    integer buffers are copied."""

    def __init__(self, model: nn.Module, decay: float = 0.999) -> None:
        self.decay = decay
        self.updates = 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def rate(self) -> float:
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.rate()
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.dtype.is_floating_point:
                s.mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                s.copy_(v)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"decay": self.decay, "updates": self.updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay, self.updates = state["decay"], state["updates"]
        self.shadow = {k: v.clone() for k, v in state["shadow"].items()}

    def copy_to(self, model: nn.Module) -> nn.Module:
        model.load_state_dict(self.shadow)
        return model


@dataclass
class TrainConfig:
    data: list[str]
    model: str
    out: str
    p: int = 6
    f: int = 0
    epochs: int = 100
    max_steps: int | None = None
    batch: int = 8
    lr: float = 5e-5
    seed: int = 0
    device: str = "cpu"
    val: list[str] = field(default_factory=list)
    resume: bool = False
    pseudo: bool = False
    val_every: int = 1
    ema: float = 0.999
    cache_dir: str | None = None
    workers: int = 0
    progress: bool = True
    logdir: str | None = None  # TensorBoard event files; None: none written
    logdir_optional: bool = False  # tensorboard missing: warn once and train on (the default dir)
    tbptt: int = 16  # stateful models: frames per back-propagation segment (inference.sequences)
    lane_frames: int = 600  # stateful models: frames a lane walks before it restarts from zero


def state_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.stem + ".last" + (out.suffix or ".pt"))


def default_logdir(out: str | Path) -> Path:
    """`rig train`'s TensorBoard folder beside the checkpoint: runs/ckpt.pt -> runs/ckpt.tb."""
    out = Path(out)
    return out.with_name(out.stem + ".tb")


_tb_warned = False


def _writer_class(cfg: TrainConfig, rank: int, log: Callable[[str], None]):
    """torch's SummaryWriter when `cfg.logdir` is to be written (rank 0); None otherwise, or when
    tensorboard is missing and the logdir optional (one warning per process)."""
    global _tb_warned
    if cfg.logdir is None:
        return None
    try:  # every process: an explicit logdir without the extra fails on all of them alike
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        reason = f"{e.name or 'tensorboard'} is missing"
        if not cfg.logdir_optional:
            raise TensorBoardUnavailable(
                f"--logdir {cfg.logdir}: TensorBoard logging needs the 'tensorboard' extra "
                f"({reason}): {TB_HINT}"
            ) from None
        if not _tb_warned and rank == 0:
            _tb_warned = True
            log(f"warning: no TensorBoard logs ({reason}; {TB_HINT}); training goes on")
        return None
    return SummaryWriter if rank == 0 else None


def _dist() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


@torch.no_grad()
def param_digest(model: nn.Module) -> str:
    """A digest of the model's parameters (names, shapes, dtypes and bytes; buffers left out:
    batch-norm statistics are per process in distributed training)."""
    h = hashlib.sha256()
    for name, p in model.named_parameters():
        t = p.detach().cpu().contiguous()
        h.update(f"{name} {tuple(t.shape)} {t.dtype}\n".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def _set_seed(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def _mean_over_ranks(values: list[float], distributed: bool, device) -> float:
    """The mean of `values` pooled over every process (NaN when there are none)."""
    acc = torch.tensor([float(np.sum(values)), float(len(values))], dtype=torch.float64)
    if distributed:
        acc = acc.to(device)
        dist.all_reduce(acc)
    total, n = acc.tolist()
    return total / n if n else float("nan")


def build_checkpoint(cfg: TrainConfig, model_state, rep, prep, train_names, val_names, metrics):
    """Everything needed to rebuild the estimator, and where its weights came from: tensors and
    plain values only (inference.checkpoint reads it with weights_only=True)."""
    return checkpoint.to_plain({
        "format": FORMAT,
        "model": cfg.model,
        "model_args": {"history": int(cfg.p)},
        "p": int(cfg.p),
        "f": int(cfg.f),
        "representation": str(rep),
        "preprocessing": prep.to_dict(),
        "train_experiments": list(train_names),
        "val_experiments": list(val_names),
        "metrics": metrics,
        "config": asdict(cfg),
        "world_size": _dist()[1],
        "state_dict": dict(model_state),
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "torch": str(torch.__version__),
    })  # fmt: skip


def train(cfg: TrainConfig, log: Callable[[str], None] = print) -> dict:
    """Train, validate, checkpoint; returns the final metrics (rank 0; other ranks return {})."""
    if cfg.model not in models.NAMES:
        raise ValueError(f"unknown model {cfg.model!r}; choose one of {', '.join(models.NAMES)}")
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed and not dist.is_initialized():
        dist.init_process_group("nccl" if cfg.device.startswith("cuda") else "gloo")
    rank, world = _dist()
    device = torch.device(cfg.device)
    if device.type == "cuda" and distributed:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    _set_seed(cfg.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    writer_class = _writer_class(cfg, rank, log)  # a missing extra: said before any data is read
    writers: list = []
    try:
        return _train(cfg, log, distributed, rank, world, device, writer_class, writers)
    finally:
        for w in writers:
            w.close()


def _train(cfg: TrainConfig, log, distributed, rank, world, device, writer_class, writers):
    """The body of `train`. The SummaryWriter (`writer_class`, rank 0) is opened once the data
    is read, so a refused run leaves no event file; it goes into `writers` for train to close."""
    run = _Run(cfg, log, distributed, rank, world, device)
    run.read_data()
    if writer_class is not None:
        run.writer = writer_class(log_dir=str(cfg.logdir))
        writers.append(run.writer)
    run.build_model()
    run.resume()
    run.wrap_for_training()
    run.fit()
    return run.report()


class _Run:
    """One run of `_train`. Its stages share the model, the optimiser, the step, the best score
    and the history, and validation and the state file read them as they stand: one object, so
    that each stage can be a method of its own."""

    def __init__(self, cfg: TrainConfig, log, distributed, rank, world, device) -> None:
        self.cfg, self.log, self.distributed = cfg, log, distributed
        self.rank, self.world, self.device = rank, world, device
        self.writer = None

    def scalar(self, tag: str, value: float, at: int) -> None:
        if self.writer is not None:
            self.writer.add_scalar(tag, value, at)

    def read_data(self) -> None:
        """Before the model or any log file: a run without training data is refused first."""
        cfg = self.cfg
        paths = find_experiments(cfg.data)
        train_paths, val_paths = split(paths, cfg.val)
        if not train_paths:
            raise ValueError("no training experiments left after taking out the validation ones")
        rep = self.rep = representation_for(models.INPUTS[cfg.model], cfg.pseudo)
        prep = self.prep = Preprocessing()
        train_set = ForceDataset(train_paths, rep, cfg.p, cfg.f, prep, cfg.cache_dir)
        self.train_set = train_set
        self.val_set = None
        if val_paths:
            self.val_set = ForceDataset(val_paths, rep, cfg.p, cfg.f, prep, cfg.cache_dir)
        if len(train_set) == 0:
            raise ValueError(f"no training windows with p={cfg.p}, f={cfg.f} in {train_set.names}")

    def build_model(self) -> None:
        """The model, its EMA and optimiser, and the steps the run takes (a resumed run counts
        against the same total)."""
        cfg, train_set, world = self.cfg, self.train_set, self.world
        model = self.model = models.build(cfg.model, history=cfg.p).to(self.device)
        stateful = self.stateful = models.info(cfg.model).stateful
        self.ema = EMA(model, cfg.ema)
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, betas=(0.9, 0.999), eps=1e-6)
        drop_last = self.drop_last = len(train_set) >= cfg.batch * world
        self.sampler = None
        if self.distributed and not stateful:
            self.sampler = DistributedSampler(train_set, world, self.rank, shuffle=True,
                                              seed=cfg.seed, drop_last=drop_last)  # fmt: skip
        steps_per_epoch = max(1, (len(train_set) // world) // cfg.batch if drop_last else 1)
        if stateful:  # truncated BPTT over lanes walking the experiments (inference.sequences)
            steps_per_epoch = Lanes(train_set.experiments, cfg.batch, cfg.tbptt, cfg.p, cfg.f,
                                    cfg.lane_frames).steps_per_epoch() // world or 1  # fmt: skip
        self.steps_per_epoch = steps_per_epoch
        total = cfg.epochs * steps_per_epoch
        if cfg.max_steps is not None:
            total = min(total, cfg.max_steps)
        self.total = total

    def resume(self) -> None:
        """Into the model, optimiser and EMA before DDP wraps the model, which takes rank 0's
        weights for every process as it is made."""
        cfg = self.cfg
        self.start_epoch, self.step, self.best, self.history = 0, 0, math.inf, []
        spath = self.spath = state_path(cfg.out)
        if cfg.resume and spath.exists():
            st = checkpoint.load_state(spath, self.device, cfg.model)
            checkpoint.apply_state(spath, st, self.model, self.opt, self.ema)
            self.start_epoch, self.step = st["epoch"], st["step"]
            self.best, self.history = float(st["best"]), st["history"]
            self.log(f"resumed from {spath} at epoch {self.start_epoch}, step {self.step}")

    def wrap_for_training(self) -> None:
        net = SequenceForward(self.model) if self.stateful else self.model
        self.net = nn.parallel.DistributedDataParallel(net) if self.distributed else net
        self.tbptt = TBPTT(self.net) if self.stateful else None
        self.eval_model = copy.deepcopy(self.model)
        self.loss_fn = nn.MSELoss()
        self.train_names = self.train_set.names
        self.val_names = self.val_set.names if self.val_set else []
        self.last_val: dict = {}

    def validate(self, epoch: int, extra: dict) -> dict:
        """With the EMA weights, which are what the checkpoint holds."""
        cfg, val_set, step = self.cfg, self.val_set, self.step
        self.ema.copy_to(self.eval_model)
        metrics = {"epoch": epoch, "step": step, "ema_updates": self.ema.updates, **extra}
        if val_set is not None and len(val_set):
            if self.stateful:  # as the estimator runs it: each experiment streamed from zero
                y, yhat, _ = predict_stream(self.eval_model, val_set, self.device)
            else:
                y, yhat = predict(self.eval_model, val_set, self.device)
            metrics["val_mae"] = float(np.mean(np.abs(yhat - y)))
            metrics["val_mse"] = float(np.mean((yhat - y) ** 2))
            if len(y) >= 2:  # the paper's relative MAE and Pearson's r (inference.evaluate)
                m = paper_metrics(y, yhat)
                metrics["val_rmae"], metrics["val_pcc"] = m["rel_mae"], m["pearson_r"]
            for key, tag in (("val_mae", "mae"), ("val_rmae", "rmae"), ("val_pcc", "pcc"),
                             ("val_mse", "mse")):  # fmt: skip
                if key in metrics:
                    self.scalar(f"val/{tag}", metrics[key], step)
        self.history.append(metrics)
        score = metrics.get("val_mae", -float(step))  # no validation set: keep the newest
        if score < self.best or val_set is None:
            self.best = score if val_set is not None else self.best
            ckpt = build_checkpoint(cfg, self.ema.shadow, self.rep, self.prep,
                                    self.train_names, self.val_names,
                                    {**metrics, "history": self.history})  # fmt: skip
            checkpoint.save(ckpt, cfg.out)
        return metrics

    def save_state(self, epoch: int) -> None:
        checkpoint.save({"format": STATE_FORMAT, "model_name": self.cfg.model,
                         "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                         "ema": self.ema.state_dict(), "epoch": epoch, "step": self.step,
                         "best": self.best, "history": self.history}, self.spath)  # fmt: skip

    def fit(self) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        cfg = self.cfg
        bar = self.bar = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
            disable=not cfg.progress or self.rank != 0,
        )  # fmt: skip
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        self.losses: list[float] = []
        self.epoch = self.start_epoch
        with bar:
            self.task = bar.add_task(cfg.model, total=self.total, completed=self.step, info="")
            while self.step < self.total:
                self.run_epoch()

    def run_epoch(self) -> None:
        """The rest of an epoch: a resumed run replays its order and skips the steps that ran."""
        epoch_losses: list[float] = []
        done_in_epoch = self.step - self.epoch * self.steps_per_epoch
        t_epoch, samples = time.perf_counter(), 0
        loader = self.epoch_loader()
        self.net.train()
        for b, batch in enumerate(loader):
            if b < done_in_epoch:  # resumed mid-epoch: replay the same order, skip what ran
                continue
            if b >= self.steps_per_epoch or self.step >= self.total:
                break
            samples += self.train_step(batch, epoch_losses)
        elapsed = time.perf_counter() - t_epoch
        self.end_epoch(epoch_losses, samples, elapsed)

    def epoch_loader(self):
        """Epoch e's order, drawn from the seed and e (and the rank), so a resumed run and every
        rerun see the same batches."""
        cfg, epoch = self.cfg, self.epoch
        if self.stateful:  # each process its own lanes, drawn from seed, epoch and rank
            seed = (cfg.seed * 100_003 + epoch) * 64 + self.rank
            loader = Lanes(self.train_set.experiments, cfg.batch, cfg.tbptt, cfg.p, cfg.f,
                           cfg.lane_frames, seed=seed)  # fmt: skip
            self.tbptt.state = None
            return loader
        if self.distributed:
            self.sampler.set_epoch(epoch)
            order = self.sampler
        else:
            g = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
            order = RandomSampler(self.train_set, generator=g)
        return DataLoader(self.train_set, cfg.batch, sampler=order, drop_last=self.drop_last,
                          num_workers=cfg.workers)  # fmt: skip

    def train_step(self, batch, epoch_losses: list[float]) -> int:
        """One optimiser step; returns the samples it took (frames, for lanes) for the epoch's
        throughput."""
        x = batch[0]
        self.opt.zero_grad(set_to_none=True)
        if self.stateful:
            loss = self.tbptt.loss(*(t.to(self.device) for t in batch))
        else:
            loss = self.loss_fn(self.net(x.to(self.device)), batch[1].to(self.device))
        loss.backward()
        self.opt.step()
        self.ema.update(self.model)
        self.step += 1
        samples = x.shape[0] * (x.shape[1] if self.stateful else 1)  # frames for lanes
        losses = self.losses
        losses.append(loss.item())
        epoch_losses.append(losses[-1])
        self.scalar("train/loss", losses[-1], self.step)
        self.scalar("train/lr", self.opt.param_groups[0]["lr"], self.step)
        info = f"loss {np.mean(losses[-20:]):.4g}"
        if "val_mae" in self.last_val:
            info += f"  val MAE {self.last_val['val_mae'] * 1e3:.1f} mN"
        self.bar.update(self.task, completed=self.step, info=info)
        return samples

    def end_epoch(self, epoch_losses: list[float], samples: int, elapsed: float) -> None:
        """Every process comes here, even in a cut-short epoch: the mean loss and the weights'
        check are collective; rank 0 then validates (when due) and writes the state."""
        cfg, step, distributed = self.cfg, self.step, self.distributed
        if samples and elapsed > 0:  # every process runs the same steps of equal batches
            self.scalar("train/throughput", samples * self.world / elapsed, step)
        finished_epoch = step >= (self.epoch + 1) * self.steps_per_epoch
        self.epoch += finished_epoch
        # the epoch's mean training loss over every process's steps
        extra = {"train_loss": _mean_over_ranks(epoch_losses, distributed, self.device)}
        if epoch_losses:
            self.scalar("train/epoch_loss", extra["train_loss"], step)
        if distributed and step >= self.total:
            # DDP keeps the parameters identical on every process: check it, and record it
            digests: list = [None] * self.world
            dist.all_gather_object(digests, param_digest(self.model))
            extra["rank_param_digests"] = digests
            if len(set(digests)) != 1:
                raise RuntimeError(f"distributed training: the processes' weights differ "
                                   f"({', '.join(digests)})")  # fmt: skip
        if self.rank == 0:
            if (finished_epoch and self.epoch % cfg.val_every == 0) or step >= self.total:
                self.last_val = self.validate(self.epoch, extra)
            self.save_state(self.epoch)
        if distributed:
            dist.barrier()

    def report(self) -> dict:
        """The final metrics on rank 0 ({} elsewhere), once the process group is gone."""
        best = self.best
        result = {"steps": self.step, "epochs": self.epoch,
                  "best_val_mae": best if math.isfinite(best) else None, "losses": self.losses,
                  "train_experiments": self.train_names, "val_experiments": self.val_names,
                  "logdir": str(self.cfg.logdir) if self.writer is not None else None,
                  **self.last_val}  # fmt: skip
        if self.distributed:
            # the DDP wrapper's reducer holds the process group and its gloo work: let it go
            # while the interpreter is whole, not at its teardown (where a rank once aborted,
            # "terminate called without an active exception", in a CI run)
            self.net = None
            gc.collect()
            dist.destroy_process_group()
        return result if self.rank == 0 else {}
