"""The training loop, on Lightning Fabric: one code path for one CPU, one GPU with mixed
precision, or several GPUs / machines with data parallelism (launched by Fabric itself or under
``torchrun``). The loop is nanoGPT-plain: every setting in ``TrainConfig``, a bounded number of
steps or seconds, and a resumable state saved every ``save_every`` steps.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from lightning_fabric import Fabric
from lightning_fabric.strategies import DDPStrategy
from torch.utils.data import DataLoader, WeightedRandomSampler
from tqdm import tqdm

from learner.datasets import DemonstrationDataset, FeedbackDataset, make_loader
from learner.hybrid import HybridObjective, HybridWeights, check_terms
from policy import keys
from policy.ufonet import UFONet

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Args:
        max_steps, max_seconds: training stops at whichever comes first.
        batch_size: per source and per device (a hybrid step sees one batch of each).
        lr, weight_decay: AdamW.
        demo_weight, feedback_weight: the hybrid loss's per-source weights (stage 1: feedback 0).
        demo_terms, feedback_terms: per-source overrides of ``learner.losses.DEFAULT_WEIGHTS``
            (``learner.hybrid.HybridWeights``; stage 2 zeroes the demonstrations' reward terms).
        recency_half_life: feedback sampling weight halves every this many annotations back.
        num_workers: blob-reading processes per loader (0: in the training process).
        save_every: steps between resumable states and progress log lines (0: never).
        eval_every, patience: with a ``validate`` callback, the held-out loss is taken every
            ``eval_every`` steps (0: never) and training stops once ``patience`` of them in a row
            have not bettered the best, which the model then gets back.
        accelerator, devices, precision: Fabric's; ``precision="auto"`` is 16-bit mixed on a GPU
            and 32-bit on a CPU.
        seed: weights of nothing here (they come from the parent), but sampling and shuffling.
    """

    max_steps: int = 200
    max_seconds: float = 600.0
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    demo_weight: float = 1.0
    feedback_weight: float = 1.0
    demo_terms: dict[str, float] = field(default_factory=dict)
    feedback_terms: dict[str, float] = field(default_factory=dict)
    recency_half_life: float = 200.0
    num_workers: int = 0
    save_every: int = 25
    eval_every: int = 0
    patience: int = 4
    accelerator: str = "auto"
    devices: int | str = 1
    precision: str = "auto"
    seed: int = 0

    def __post_init__(self) -> None:
        problems = []
        if self.max_steps < 1 or not self.max_seconds > 0:
            problems.append(f"max_steps={self.max_steps} must be >= 1 and max_seconds={self.max_seconds} > 0")
        if self.eval_every < 0 or self.patience < 1:
            problems.append(f"eval_every={self.eval_every} must be >= 0 and patience={self.patience} >= 1")
        if self.batch_size < 1 or self.num_workers < 0 or self.save_every < 0:
            problems.append(f"batch_size={self.batch_size} must be >= 1, num_workers={self.num_workers} and "
                            f"save_every={self.save_every} >= 0")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            problems.append(f"lr={self.lr} must be a positive number")
        for terms in (self.demo_terms, self.feedback_terms):
            try:
                check_terms(terms)
            except ValueError as error:
                problems.append(str(error))
        if problems:
            raise ValueError("invalid TrainConfig: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainResult:
    """What a training run did: steps, seconds, mean loss per term over the run, samples/s, and
    the seconds spent waiting for data (blob reads) versus computing."""

    steps: int
    seconds: float
    data_seconds: float
    losses: dict[str, float]
    samples_per_second: float
    resumed_from: int
    validation: list[tuple[int, float]] = field(default_factory=list)  # (step, held-out loss) when taken
    best_step: int | None = None  # the step whose weights the model kept, when validated


def make_fabric(config: TrainConfig) -> Fabric:
    """Fabric for this machine: DDP (gloo on CPUs, NCCL on GPUs) whenever more than one device."""
    cuda = torch.cuda.is_available() and config.accelerator in ("auto", "cuda", "gpu")
    precision = config.precision if config.precision != "auto" else ("16-mixed" if cuda else "32-true")
    devices = config.devices
    if devices == "auto":
        devices = torch.cuda.device_count() if cuda else 1
    several = int(devices) > 1
    strategy: Any = DDPStrategy(find_unused_parameters=True) if several else "auto"
    return Fabric(accelerator=config.accelerator, devices=devices, precision=precision, strategy=strategy)


def _forever(loader: DataLoader) -> Iterator[dict[str, torch.Tensor]]:
    """Batches without end: a new pass (reshuffled, resampled) whenever one is used up."""
    while True:
        yielded = False
        for batch in loader:
            yielded = True
            yield batch
        if not yielded:
            raise ValueError("a training dataset is smaller than one batch")


def _loaders(demo: DemonstrationDataset | None, feedback: FeedbackDataset | None,
             config: TrainConfig) -> tuple[DataLoader | None, DataLoader | None]:
    demo_loader = feedback_loader = None
    if demo is not None and len(demo) and config.demo_weight > 0:
        demo_loader = make_loader(demo, min(config.batch_size, len(demo)), shuffle=True,
                                  num_workers=config.num_workers, drop_last=True)
    if feedback is not None and len(feedback) and config.feedback_weight > 0:
        sampler = WeightedRandomSampler(feedback.recency_weights(config.recency_half_life), len(feedback))
        feedback_loader = make_loader(feedback, min(config.batch_size, len(feedback)), sampler=sampler,
                                      num_workers=config.num_workers, drop_last=True)
    if demo_loader is None and feedback_loader is None:
        raise ValueError("nothing to train on: no demonstrations and no feedback")
    return demo_loader, feedback_loader


def train(fabric: Fabric, model: UFONet, demo: DemonstrationDataset | None, feedback: FeedbackDataset | None,
          config: TrainConfig, *, state_path: Path | None = None, state_key: dict[str, Any] | None = None,
          on_step: Callable[[int, dict[str, float]], None] | None = None,
          validate: Callable[[UFONet], float] | None = None) -> TrainResult:
    """Train ``model`` in place on the hybrid objective for ``config.max_steps`` or
    ``config.max_seconds``.

    With ``state_path``, the model, optimiser and step count are saved there every
    ``save_every`` steps (written beside it, then renamed: a kill never leaves half a state), and
    a run whose state file carries the same ``state_key`` (e.g. parent version and data
    watermark) goes on from it instead of starting over. ``on_step(step, losses)`` is called
    after every step on rank 0 (progress, tests). ``validate(model)`` is the held-out loss
    ``config.eval_every`` and ``config.patience`` stop on (rank 0 takes it; every rank stops)."""
    fabric.seed_everything(config.seed + fabric.global_rank)
    objective = HybridObjective(model, HybridWeights(demo=config.demo_weight, feedback=config.feedback_weight,
                                                     demo_terms=config.demo_terms,
                                                     feedback_terms=config.feedback_terms))
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    objective, optimizer = fabric.setup(objective, optimizer)
    demo_loader, feedback_loader = _loaders(demo, feedback, config)
    loaders = fabric.setup_dataloaders(*[x for x in (demo_loader, feedback_loader) if x is not None])
    loaders = list(loaders) if isinstance(loaders, (list, tuple)) else [loaders]
    demo_iter = _forever(loaders.pop(0)) if demo_loader is not None else None
    feedback_iter = _forever(loaders.pop(0)) if feedback_loader is not None else None
    state = {"model": objective.model, "optimizer": optimizer, "step": 0, "key": state_key or {}, "elapsed": 0.0}
    resumed = _resume(fabric, state, state_path)
    sums: dict[str, float] = defaultdict(float)
    counted = samples = 0
    data_seconds = 0.0
    run_start = time.monotonic()
    start = run_start - state["elapsed"]
    stopper = _EarlyStop(config, validate) if validate is not None and config.eval_every else None
    objective.train()
    bar = tqdm(total=config.max_steps, initial=state["step"], desc="training", unit="step",
               disable=not fabric.is_global_zero or not os.isatty(2), leave=False)
    while state["step"] < config.max_steps and time.monotonic() - start < config.max_seconds:
        fetched = time.monotonic()
        demo_batch = next(demo_iter) if demo_iter is not None else None
        feedback_batch = next(feedback_iter) if feedback_iter is not None else None
        data_seconds += time.monotonic() - fetched
        samples += sum(len(b[keys.XYZ]) for b in (demo_batch, feedback_batch) if b is not None)
        losses = objective(demo_batch, feedback_batch)
        optimizer.zero_grad(set_to_none=True)
        fabric.backward(losses["total"])
        optimizer.step()
        state["step"] += 1
        values = {name: float(value.detach()) for name, value in losses.items()}
        for name, value in values.items():
            sums[name] += value
        counted += 1
        bar.update(1)
        if on_step is not None and fabric.is_global_zero:
            on_step(state["step"], values)
        if stopper is not None and state["step"] % config.eval_every == 0:
            stop = fabric.broadcast(stopper.check(model, state["step"]) if fabric.is_global_zero else None)
            objective.train()
            if stop:
                log.info("held-out loss has not improved for %d checks: stopping at step %d (best step %d)",
                         config.patience, state["step"], stopper.best_step)
                break
        if config.save_every and state["step"] % config.save_every == 0:
            state["elapsed"] = time.monotonic() - start
            if fabric.is_global_zero:
                log.info("step %d/%d after %.0f s: loss %.4g", state["step"], config.max_steps, state["elapsed"],
                         values["total"])
            if state_path is not None:
                _sync_buffers(fabric, model)
                _save(fabric, state, state_path)
    bar.close()
    if stopper is not None:
        stopper.restore(fabric, model)
    _sync_buffers(fabric, model)
    seconds = time.monotonic() - start
    samples *= fabric.world_size
    run_seconds = time.monotonic() - run_start
    return TrainResult(steps=state["step"], seconds=seconds, data_seconds=data_seconds,
                       losses={name: value / max(counted, 1) for name, value in sums.items()},
                       samples_per_second=samples / max(run_seconds, 1e-9), resumed_from=resumed,
                       validation=stopper.history if stopper else [], best_step=stopper.best_step if stopper else None)


class _EarlyStop:
    """The best held-out loss so far, the weights that had it, and whether to stop."""

    def __init__(self, config: TrainConfig, validate: Callable[[UFONet], float]) -> None:
        self.validate, self.patience = validate, config.patience
        self.best = math.inf
        self.best_step: int | None = None
        self.best_weights: dict[str, torch.Tensor] | None = None
        self.history: list[tuple[int, float]] = []

    def check(self, model: UFONet, step: int) -> bool:
        loss = float(self.validate(model))
        self.history.append((step, loss))
        if loss < self.best:  # a NaN never is
            self.best, self.best_step = loss, step
            self.best_weights = {name: value.detach().clone() for name, value in model.state_dict().items()}
        return sum(1 for s, _ in self.history if s > (self.best_step or 0)) >= self.patience

    def restore(self, fabric: Fabric, model: UFONet) -> None:
        """Give the model the best weights (rank 0's, on every rank)."""
        weights = fabric.broadcast(self.best_weights if fabric.is_global_zero else None)
        if weights is not None:
            model.load_state_dict(weights)


def _sync_buffers(fabric: Fabric, model: UFONet) -> None:
    """Give every rank rank 0's buffers (batch-norm running statistics). DDP broadcasts them at
    the start of each forward pass, so after the last step each rank holds its own local update;
    without this the ranks' models would differ in them."""
    if fabric.world_size > 1:
        for buffer in model.buffers():
            torch.distributed.broadcast(buffer.data, src=0)


def _save(fabric: Fabric, state: dict[str, Any], path: Path) -> None:
    """The state beside ``path``, then renamed over it (rank 0 writes; every rank waits)."""
    partial = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    fabric.save(partial, state)
    if fabric.is_global_zero:
        os.replace(partial, path)
    fabric.barrier()


def _resume(fabric: Fabric, state: dict[str, Any], path: Path | None) -> int:
    """Load a saved state whose key matches; the step it resumes from (0: a fresh start)."""
    if path is None or not path.is_file():
        return 0
    saved = torch.load(path, map_location="cpu", weights_only=False)
    if saved.get("key") != state["key"]:
        log.info("ignoring training state %s: it belongs to %s, not %s", path, saved.get("key"), state["key"])
        return 0
    fabric.load(path, state)
    log.info("resuming training from step %d (%s)", state["step"], path)
    return int(state["step"])
