"""Train the denoiser and the body-part coordinator.

    python -m models.train --config models/configs/shipped.json --out checkpoints/shipped [--device cpu|cuda] [--resume]
    torchrun --nproc_per_node 2 -m models.train --config ... --out ...      # DistributedDataParallel

Config (JSON, every section optional, merged over :data:`DEFAULTS`): ``model`` (DenoiserConfig),
``coordinator`` (CoordinatorConfig + ``enabled``), ``diffusion`` (schedule + ``prediction``), ``data``
(``fixed_pairs_only`` = MotionCutMix off, ``normalizer`` path), ``train`` (below), ``sampler`` (the
defaults exported with the weights).

Each step: a triplet batch (``models.data.TripletSampler``: edited/original canonical windows, the
instruction, the progress indicator) -> features (``Normalizer``), instruction embeddings from the
shipped text encoder (``models.text_cache``), instruction dropout ``cfg_dropout`` (zero vector, the
sampler's unconditional branch), ``t ~ U{0..T-1}``, ``x_t = q_sample(edited)`` with the 2 context frames
clean, loss = MSE of the prediction (x0 or eps) on frames 2-15. The coordinator gets a window batch
(``models.data.CoordinatorSampler``: natural = 1, composited = 0), noised to a random step
``t ~ U{0..coordinator.t_max}`` (half the batch at ``t = 0``, the step the sampler queries it at), and a
BCE loss. ``train.only = "coordinator"`` skips the denoiser update (its weights are written unchanged).

Coordinator fine-tuning from an existing run (its config, denoiser, coordinator and normaliser)::

    python -m models.train --init-from checkpoints/shipped/last.pt --out checkpoints/shipped_coord \
        --set train.only=coordinator --set coordinator.t_max=20 --set coordinator.velocity_features=true \
        --set train.coordinator_lr=1e-4 --set train.max_steps=100000 --max-minutes 12 --threads 2

(a different coordinator network, here one with velocity inputs, starts from scratch; the same one
continues from the checkpoint's coordinator). On real windows (8 min, 1 thread, 512 held-out clean
windows): positions only 63 % accuracy, with velocity features 75 % (chance 50 %).

Determinism and resume: the data and noise of step ``s`` on rank ``r`` are drawn from generators seeded
by ``(seed, r, s)``, so a run resumed from ``OUT/last.pt`` (weights, optimiser and EMA states, step,
history) continues exactly as the uninterrupted run would. Training stops cleanly (checkpoint saved)
at ``train.max_steps``, at the wall-clock limit ``train.max_minutes`` or on SIGINT/SIGTERM.

Outputs in ``OUT``: ``last.pt`` (format in :func:`save_checkpoint`), ``log.jsonl``, ``loss.png``.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import re
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from motionrefit_addon.core.diffusion import PREDICTIONS, NoiseSchedule, q_sample_from, x0_from_eps_with
from motionrefit_addon.core.normalize import Normalizer
from motionrefit_addon.core.skeleton import EDIT_PARTS, KEYPOINT_PARENTS, NUM_KEYPOINTS
from motionrefit_addon.core.settings import (DEFAULT_COORDINATOR_STEPS, DEFAULT_COORDINATOR_STRENGTH, DEFAULT_GUIDANCE,
                                             DEFAULT_STEPS)

from .networks import CONTEXT, Coordinator, CoordinatorConfig, Denoiser, DenoiserConfig, count_parameters

REPO = Path(__file__).resolve().parents[1]

DEFAULTS: dict[str, dict[str, Any]] = {
    "model": DenoiserConfig().to_dict(),
    # t_max: the coordinator trains on q(x_t | x0) at t in [0, t_max] only (None: every step, the
    # behaviour of checkpoints made before the key existed); the sampler applies its guidance only
    # at DDIM steps with t <= t_max (the sampler queries it in the final low-noise steps)
    "coordinator": {**CoordinatorConfig().to_dict(), "enabled": True, "t_max": None},
    "diffusion": {"num_steps": 100, "kind": "cosine", "prediction": "x0"},
    # triplets: models.data.triplets.TripletConfig overrides (model v2's augmentations: source_context_prob,
    # speed_prob, mirror_prob, ...); {} = the first models' triplets
    "data": {"fixed_pairs_only": False, "normalizer": "models/data/normalizer.json", "triplets": {}},
    "train": {
        "seed": 0,
        "batch_size": 128,               # global (split over DDP ranks)
        "coordinator_batch_size": 64,
        "lr": 3e-4,
        "coordinator_lr": 3e-4,
        "weight_decay": 0.01,
        "warmup_steps": 200,
        "min_lr_fraction": 0.1,          # cosine decay to this fraction of lr at the end
        "lr_clock": "steps",             # "steps": decay over max_steps (exactly resumable);
                                         # "wall": over max(step/max_steps, minutes/max_minutes)
        "grad_clip": 1.0,
        "cfg_dropout": 0.1,
        "pelvis_loss_weight": 1.0,       # weight of the 3 pelvis channels in the denoiser MSE (the other 81: 1)
        "part_loss_weight": 0.0,         # weight of the part head's BCE (model.part_head; 0 = no part loss)
        "velocity_loss_weight": 0.0,     # weight of an MSE on frame-to-frame differences of x0 (from the last
                                         # context frame on; 0 = none): a plain MSE weighs a motion's parts
                                         # by their energy, so a fast, small swing counts little against a
                                         # slow drift; differences weigh frequency f by about f^2
        "kept_part_loss_weight": 1.0,    # weight of the keypoint channels of the parts the edit kept (the
                                         # triplet's "parts" = 0), against 1 for the parts it changed; mean
                                         # weight kept at 1 (1 = the plain MSE). A part counts as kept only when
                                         # the parts it hangs from are kept too (see kept_channel_weights)
        "coordinator_every": 1,          # train the coordinator on every k-th step only (it ships off: spend less)
        "ema_decay": 0.999,              # 0 disables the EMA copy of the denoiser
        "coordinator_clean_fraction": 0.5,
        "max_steps": 20000,
        # cooldown: from step cooldown_start the rate falls linearly from the schedule's value there to 0
        # over cooldown_steps, and the run ends at cooldown_start + cooldown_steps (a branch of a long run
        # to export, as in warmup-stable-decay schedules; the main run goes on at its own rate)
        "cooldown_start": None,
        "cooldown_steps": 0,
        "max_minutes": 0,                # wall-clock limit over all (resumed) runs; 0 = none
        "val_every": 500,
        "val_size": 256,
        "checkpoint_every": 500,
        "log_every": 25,
        "threads": 2,
        "workers": 0,                    # DataLoader worker processes building the step batches (0 = in-process);
                                         # step s's batch is the same either way (see BatchMaker)
        "prefetch_factor": 4,            # batches each worker builds ahead
        "progress_bar": True,
        "only": "all",                   # "coordinator": train only the coordinator (denoiser frozen,
                                         # copied unchanged), e.g. fine-tuning via --init-from
    },
    # the sampler settings the export writes into the manifest's sampler_defaults (core.settings.EditSettings);
    # root_guidance None: the root channels get the same guidance as the rest
    "sampler": {"steps": DEFAULT_STEPS, "guidance": DEFAULT_GUIDANCE, "root_guidance": None,
                "coordinator_strength": DEFAULT_COORDINATOR_STRENGTH, "coordinator_steps": DEFAULT_COORDINATOR_STEPS},
}


TRAIN_ONLY = ("all", "coordinator")
#: coordinator keys that are training settings, not part of the network architecture
COORDINATOR_TRAINING_KEYS = ("enabled", "t_max")


# ----------------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------------
def merge_config(overrides: dict | None) -> dict:
    """``DEFAULTS`` with ``overrides`` applied section by section; unknown sections/keys are errors."""
    cfg = copy.deepcopy(DEFAULTS)
    for section, values in (overrides or {}).items():
        if section.startswith("_"):           # "_comment" etc.
            continue
        if section not in cfg:
            raise ValueError(f"unknown config section {section!r}; known: {sorted(cfg)}")
        unknown = set(values) - set(cfg[section])
        if unknown:
            raise ValueError(f"unknown keys {sorted(unknown)} in config section {section!r}; "
                             f"known: {sorted(cfg[section])}")
        cfg[section].update(values)
    t_max, num_steps = cfg["coordinator"]["t_max"], int(cfg["diffusion"]["num_steps"])
    if t_max is not None and not (isinstance(t_max, int) and 0 <= t_max < num_steps):
        raise ValueError(f"coordinator.t_max must be null (every step) or an integer in [0, {num_steps - 1}], "
                         f"got {t_max!r}")
    if cfg["train"]["only"] not in TRAIN_ONLY:
        raise ValueError(f"train.only must be one of {TRAIN_ONLY}, got {cfg['train']['only']!r}")
    if cfg["train"]["only"] == "coordinator" and not cfg["coordinator"]["enabled"]:
        raise ValueError("train.only='coordinator' needs coordinator.enabled=true")
    if cfg["diffusion"]["prediction"] not in PREDICTIONS:
        raise ValueError(f"diffusion.prediction must be one of {PREDICTIONS}, got {cfg['diffusion']['prediction']!r}")
    return cfg


def load_config(path: Path | str) -> dict:
    with open(path) as f:
        return merge_config(json.load(f))


def denoiser_config(cfg: dict) -> DenoiserConfig:
    return DenoiserConfig.from_dict(cfg["model"])


def coordinator_config(cfg: dict) -> CoordinatorConfig:
    return CoordinatorConfig.from_dict({k: v for k, v in cfg["coordinator"].items()
                                        if k not in COORDINATOR_TRAINING_KEYS})


def architecture(cfg: dict) -> dict:
    """The sections a checkpoint's weights depend on (model, coordinator network, diffusion, data),
    without the settings that may change on resume or when fine-tuning from a checkpoint: the coordinator's
    training settings (``enabled``, ``t_max``) and the triplet augmentations (``data.triplets``: which
    training samples are drawn, not what the weights mean; the checkpoint records the latest) and the
    networks' dropout rates (a training setting: no parameter depends on them)."""
    cfg = merge_config(cfg)
    data = {k: v for k, v in cfg["data"].items() if k != "triplets"}
    model = {k: v for k, v in cfg["model"].items() if k != "dropout"}
    coordinator = {k: v for k, v in coordinator_config(cfg).to_dict().items() if k != "dropout"}
    return {"model": model, "coordinator": coordinator, "diffusion": cfg["diffusion"], "data": data}


#: model options a run may switch on when it starts from weights without them (``--init-from``): each adds
#: modules that start at zero, so the grown network computes what the old one did (:func:`grows`)
GROWTH_OPTIONS = ("adaptive_norm",)
#: state_dict keys of those modules (``blocks.<i>.mod.*``, :class:`models.networks.Block`)
GROWN_KEY = re.compile(r"^blocks\.\d+\.mod\.")
_BLOCK_KEY = re.compile(r"^blocks\.(\d+)\.")


def grows(theirs: dict, ours: dict) -> bool:
    """Whether architecture ``ours`` (:func:`architecture`) is ``theirs`` grown: some :data:`GROWTH_OPTIONS`
    switched on and/or more blocks (``model.n_layers``, appended as identities), everything else equal."""
    a, b = dict(theirs["model"]), dict(ours["model"])
    if a == b:
        return False
    for key in GROWTH_OPTIONS:
        if a.get(key, False) and not b.get(key, False):
            return False
        a.pop(key, None), b.pop(key, None)
    if int(b.pop("n_layers")) < int(a.pop("n_layers")):
        return False
    return a == b and {k: v for k, v in theirs.items() if k != "model"} == {k: v for k, v in ours.items() if k != "model"}


def model_version_of(ck: dict) -> str:
    """``step-N`` for a checkpoint at step N; ``step-S+N`` for a run grown (:func:`grows`) from a checkpoint at
    step S and trained N steps since (``V+N`` when that checkpoint was itself grown, named V), so the name
    keeps the steps the weights have seen."""
    step = int(ck.get("step", 0))
    init = ck.get("init_from") or {}
    if "grown_from" in init and "step" in init:
        return f"{init.get('version') or 'step-%d' % int(init['step'])}+{step}"
    return f"step-{step}"


def coordinator_t_limit(cfg: dict) -> int:
    """Largest diffusion step the coordinator trains at (``coordinator.t_max``, or ``T - 1`` when null)."""
    t_max = cfg["coordinator"]["t_max"]
    return int(cfg["diffusion"]["num_steps"]) - 1 if t_max is None else int(t_max)


# ----------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------
@dataclass
class TrainingData:
    """Samplers (``.sample(n, rng) -> dict``) for training and validation, plus the normaliser."""

    triplets: Any
    triplets_val: Any
    coordinator: Any
    coordinator_val: Any
    normalizer: Normalizer


def real_training_data(cfg: dict, pack: Path | str | None = None) -> TrainingData:
    """The Bandai Namco samplers of ``models.data.triplets`` (train and val splits) and the committed
    normaliser statistics. ``data.fixed_pairs_only`` turns MotionCutMix off (the ablation).

    ``pack``: a corpus pack (``python -m models.data pack``) to load the splits and the style pairs' DTW
    alignments from instead of ``cache/corpus`` (see :mod:`models.data.pack`)."""
    try:
        from .data.triplets import CoordinatorSampler, TripletConfig, TripletSampler
    except ImportError as exc:
        raise SystemExit(f"models.data.triplets is not importable ({exc}); "
                         "the data package must be in place before training") from exc
    norm_path = REPO / cfg["data"]["normalizer"]
    if not norm_path.is_file():
        raise SystemExit(f"normaliser statistics {norm_path} are missing: fit them with models.data "
                         "(models/data/normalizer.py) first")
    normalizer = Normalizer.from_dict(json.loads(norm_path.read_text()))
    from .data.corpus import Corpus
    from .data.splits import split_ids

    triplet_cfg = TripletConfig.from_dict({**cfg["data"].get("triplets", {}),
                                           "fixed_pairs_only": bool(cfg["data"]["fixed_pairs_only"])})
    if pack is not None:
        from .data.pack import load_pack
        loaded = load_pack(pack)
        train_corpus, val_corpus = loaded.corpus("train"), loaded.corpus("val")
        triplets = loaded.triplet_sampler("train", triplet_cfg)
        triplets_val = loaded.triplet_sampler("val", triplet_cfg)
    else:
        train_corpus, val_corpus = Corpus.load(split_ids("train")), Corpus.load(split_ids("val"))
        triplets = TripletSampler(train_corpus, split="train", config=triplet_cfg)
        triplets_val = TripletSampler(val_corpus, split="val", config=triplet_cfg)
    return TrainingData(
        triplets=triplets,
        triplets_val=triplets_val,
        coordinator=CoordinatorSampler(train_corpus, split="train"),
        coordinator_val=CoordinatorSampler(val_corpus, split="val"),
        normalizer=normalizer,
    )


def _features(normalizer: Normalizer, kp: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(normalizer.encode(kp))


def _parts_above() -> tuple[tuple[int, ...], ...]:
    """For each of :data:`EDIT_PARTS` (in order), the indices of the other parts its keypoints hang from in
    :data:`KEYPOINT_PARENTS` (pelvis-relative positions: a turned pelvis moves every keypoint, a bent spine
    the arms it carries)."""
    names = list(EDIT_PARTS)
    part_of = {j: k for k, name in enumerate(names) for j in EDIT_PARTS[name]}
    out = []
    for k, name in enumerate(names):
        above = set()
        for j in EDIT_PARTS[name]:
            p = KEYPOINT_PARENTS[j]
            while p >= 0:
                above.add(part_of.get(p, k))
                p = KEYPOINT_PARENTS[p]
        out.append(tuple(sorted(above - {k})))
    return tuple(out)


_PARTS_ABOVE = _parts_above()
_PART_CHANNELS = tuple([3 * j + a for j in EDIT_PARTS[name] for a in range(3)] for name in EDIT_PARTS)


def kept_channel_weights(parts: torch.Tensor, kept_weight: float) -> torch.Tensor:
    """``(n, 84)`` loss weights from the triplets' changed parts ``(n, len(EDIT_PARTS))`` (1 = changed):
    ``kept_weight`` on the feature channels of each part the edit kept, 1 elsewhere (channels of no part,
    changed parts, and parts below a changed one, whose pelvis-relative positions move with it)."""
    weight = torch.ones(parts.shape[0], NUM_KEYPOINTS * 3, dtype=torch.float32, device=parts.device)
    for k, channels in enumerate(_PART_CHANNELS):
        kept = (parts[:, (k,) + _PARTS_ABOVE[k]] < 0.5).all(dim=1)
        weight[:, channels] = torch.where(kept, kept_weight, 1.0)[:, None]
    return weight


def _step_seed(seed: int, rank: int, step: int, stream: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step, stream]).generate_state(1, dtype=np.uint64)[0]) >> 1


# ----------------------------------------------------------------------------------------------
# batches: in-process or from DataLoader workers, the same for a step either way
# ----------------------------------------------------------------------------------------------
class BatchMaker:
    """Builds the training batches of a step from the samplers, the normaliser and ``embed``: a pure
    function of ``(config, data, rank, world size, step)``, so a DataLoader worker process builds exactly
    what :meth:`Trainer.step` would in-process. Holds no networks (cheap to copy into workers)."""

    def __init__(self, cfg: dict, data: TrainingData, embed: Callable[[list[str]], np.ndarray],
                 rank: int = 0, world_size: int = 1):
        self.cfg, self.data, self.embed = cfg, data, embed
        self.rank, self.world_size = rank, world_size
        self.num_steps = int(cfg["diffusion"]["num_steps"])

    def denoiser_batch(self, rng: np.random.Generator, gen: torch.Generator, n: int, dropout: float,
                       sampler=None) -> dict:
        b = (sampler or self.data.triplets).sample(n, rng)
        x0 = _features(self.data.normalizer, b["edited"])
        orig = _features(self.data.normalizer, b["original"])
        text = torch.from_numpy(np.asarray(self.embed(list(b["instruction"])), dtype=np.float32))
        if dropout > 0:
            keep = (torch.rand(n, generator=gen) >= dropout).float()[:, None]
            text = text * keep
        t = torch.randint(0, self.num_steps, (n,), generator=gen)
        noise = torch.randn(x0.shape, generator=gen)
        progress = torch.from_numpy(np.asarray(b["progress"], dtype=np.float32))
        out = {"x0": x0, "original": orig, "text": text, "t": t, "noise": noise, "progress": progress}
        if "parts" in b:
            out["parts"] = torch.from_numpy(np.asarray(b["parts"], dtype=np.float32))
        return out

    def coordinator_batch(self, rng: np.random.Generator, gen: torch.Generator, n: int, sampler=None) -> dict:
        b = (sampler or self.data.coordinator).sample(n, rng)
        x0 = _features(self.data.normalizer, b["window"])
        t = torch.randint(0, coordinator_t_limit(self.cfg) + 1, (n,), generator=gen)
        clean = torch.rand(n, generator=gen) < self.cfg["train"]["coordinator_clean_fraction"]
        t = torch.where(clean, torch.zeros_like(t), t)
        noise = torch.randn(x0.shape, generator=gen)
        return {"x0": x0, "t": t, "noise": noise, "label": torch.from_numpy(np.asarray(b["label"], np.float32))}

    def step_batches(self, step: int) -> dict:
        """``{"step", "denoiser": batch or None, "coordinator": batch or None}`` of training step ``step``:
        data and noise from generators seeded by ``(seed, rank, step)``, the denoiser's batch drawn first."""
        tc = self.cfg["train"]
        rng = np.random.default_rng(_step_seed(tc["seed"], self.rank, step, 0))
        gen = torch.Generator().manual_seed(_step_seed(tc["seed"], self.rank, step, 1))
        out = {"step": int(step), "denoiser": None, "coordinator": None}
        if tc["only"] == "all":
            n = max(tc["batch_size"] // self.world_size, 1)
            out["denoiser"] = self.denoiser_batch(rng, gen, n, tc["cfg_dropout"])
        if self.cfg["coordinator"]["enabled"] and step % max(int(tc["coordinator_every"]), 1) == 0:
            nc = max(tc["coordinator_batch_size"] // self.world_size, 1)
            out["coordinator"] = self.coordinator_batch(rng, gen, nc)
        return out


class _StepDataset(torch.utils.data.Dataset):
    """Item ``s`` = :meth:`BatchMaker.step_batches` ``(s)``. In a worker process the instruction embedder is
    replaced by ``embed_factory()`` on first use (an ONNX session per process, never one shared across fork)."""

    def __init__(self, maker: BatchMaker, embed_factory: Callable[[], Callable] | None):
        self.maker, self.embed_factory = maker, embed_factory
        self._pid = os.getpid()

    def __len__(self) -> int:
        return int(self.maker.cfg["train"]["max_steps"])

    def __getitem__(self, step: int) -> dict:
        if self._pid != os.getpid():
            if self.embed_factory is not None:
                self.maker.embed = self.embed_factory()
            self._pid = os.getpid()
        return self.maker.step_batches(int(step))

    def __getstate__(self):          # spawn: the parent's embedder (an ONNX session) stays behind
        state = dict(self.__dict__)
        state["maker"] = copy.copy(self.maker)
        state["maker"].embed = None
        state["_pid"] = None
        return state


class LoaderBatches:
    """Step batches built ahead by ``workers`` DataLoader processes, delivered in step order from ``start``:
    ``source(s)`` returns what ``maker.step_batches(s)`` would. ``embed_factory`` makes each worker's
    instruction embedder (default: the maker's own, fine for pure functions; use one ONNX session per worker
    for the text encoder, see :class:`WorkerEmbeddings`)."""

    def __init__(self, maker: BatchMaker, start: int, stop: int, workers: int, *, prefetch_factor: int = 4,
                 pin_memory: bool = False, embed_factory: Callable[[], Callable] | None = None):
        import multiprocessing as mp
        if workers < 1:
            raise ValueError(f"LoaderBatches needs at least one worker, got {workers}")
        context = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        self.loader = torch.utils.data.DataLoader(
            _StepDataset(maker, embed_factory), batch_size=None, sampler=range(int(start), int(stop)),
            num_workers=int(workers), prefetch_factor=int(prefetch_factor), pin_memory=pin_memory,
            multiprocessing_context=context, persistent_workers=False)
        self.next_step = int(start)
        self._it = iter(self.loader)

    def __call__(self, step: int) -> dict:
        if step != self.next_step:
            raise RuntimeError(f"LoaderBatches delivers steps in order: asked for step {step}, "
                               f"the next one built is {self.next_step}")
        batch = next(self._it)
        if batch["step"] != step:
            raise RuntimeError(f"a worker delivered step {batch['step']} for step {step}")
        self.next_step += 1
        return batch

    def close(self) -> None:
        """Stop the workers (batches built ahead are dropped)."""
        it, self._it = self._it, None
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()


class WorkerEmbeddings:
    """Picklable factory of a worker's instruction embedder: the shipped text encoder on one thread
    (``weights_folder``, default the shipped one), memory only, pre-filled with ``table`` ``(texts, vectors)``
    (a corpus pack's embedding table) when given."""

    def __init__(self, weights_folder: Path | str | None = None,
                 table: tuple[list[str], np.ndarray] | None = None):
        self.weights_folder = None if weights_folder is None else Path(weights_folder)
        self.table = table

    def __call__(self):
        from .text_cache import InstructionEmbeddings
        embed = InstructionEmbeddings.shipped(self.weights_folder, threads=1, cache_dir=None)
        if self.table is not None:
            embed.add(*self.table)
        return embed


# ----------------------------------------------------------------------------------------------
# losses
# ----------------------------------------------------------------------------------------------
class Trainer:
    """Holds the networks, optimisers and schedule; one :meth:`step` = one denoiser + one coordinator update."""

    def __init__(self, cfg: dict, data: TrainingData, embed: Callable[[list[str]], np.ndarray],
                 device: torch.device, rank: int = 0, world_size: int = 1):
        self.cfg, self.data, self.embed, self.device = cfg, data, embed, device
        self.rank, self.world_size = rank, world_size
        tc = cfg["train"]
        self.schedule = NoiseSchedule.from_dict(cfg["diffusion"])
        self.prediction = cfg["diffusion"]["prediction"]
        self.alpha_bar = torch.tensor(self.schedule.alpha_bar, dtype=torch.float32)
        torch.manual_seed(tc["seed"])                      # identical initial weights on every rank
        self.denoiser = Denoiser(denoiser_config(cfg)).to(device)
        self.coordinator_enabled = bool(cfg["coordinator"]["enabled"])
        self.train_denoiser = tc["only"] == "all"
        self.init_from: dict | None = None     # {"path", "step"} of the --init-from checkpoint
        self.coordinator = Coordinator(coordinator_config(cfg)).to(device)
        self.ema = copy.deepcopy(self.denoiser).eval() if tc["ema_decay"] > 0 else None
        self.den_train, self.coord_train = self.denoiser, self.coordinator
        if not self.train_denoiser:
            self.denoiser.requires_grad_(False)
        if world_size > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP
            ids = [device.index] if device.type == "cuda" else None
            if self.train_denoiser:
                self.den_train = DDP(self.denoiser, device_ids=ids)
            if self.coordinator_enabled:
                self.coord_train = DDP(self.coordinator, device_ids=ids)
        self.opt = torch.optim.AdamW(self.denoiser.parameters(), lr=tc["lr"], weight_decay=tc["weight_decay"])
        self.coord_opt = torch.optim.AdamW(self.coordinator.parameters(), lr=tc["coordinator_lr"],
                                           weight_decay=tc["weight_decay"])
        self.step_count = 0
        self.minutes_before = 0.0          # training minutes of earlier (resumed) runs
        self.run_start = time.monotonic()
        self.history: list[dict] = []
        self._val_cache: dict | None = None
        self.warm_restart_at: int | None = None   # step of a compact-state resume (its warm-up restarts)
        self.batches = BatchMaker(cfg, data, embed, rank, world_size)
        #: step -> that step's batches (BatchMaker.step_batches, or LoaderBatches: the same, built ahead)
        self.batch_source: Callable[[int], dict] = self.batches.step_batches

    # -- learning rate -------------------------------------------------------------------------
    def minutes(self) -> float:
        """Training minutes so far, over all resumed runs."""
        return self.minutes_before + (time.monotonic() - self.run_start) / 60

    def lr_factor(self, step: int) -> float:
        """Linear warm-up, then cosine decay to ``min_lr_fraction`` (by steps, or by steps or wall clock)."""
        tc = self.cfg["train"]
        if step < tc["warmup_steps"]:
            return (step + 1) / tc["warmup_steps"]
        restart = 1.0      # after a compact-state resume (fresh optimiser moments) the warm-up is repeated
        if self.warm_restart_at is not None and step - self.warm_restart_at < tc["warmup_steps"]:
            restart = (step - self.warm_restart_at + 1) / tc["warmup_steps"]
        span = max(tc["max_steps"] - tc["warmup_steps"], 1)
        cooldown = self.cooldown
        held = step if cooldown is None else min(step, cooldown[0])   # the cosine holds at the cooldown's start
        frac = (held - tc["warmup_steps"]) / span
        if tc["lr_clock"] == "wall" and tc["max_minutes"]:
            frac = max(frac, self.minutes() / tc["max_minutes"])
        elif tc["lr_clock"] not in ("steps", "wall"):
            raise ValueError(f"train.lr_clock must be 'steps' or 'wall', got {tc['lr_clock']!r}")
        frac = min(frac, 1.0)
        lo = tc["min_lr_fraction"]
        return restart * (lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * frac))) * self.cooldown_factor(step)

    @property
    def cooldown(self) -> tuple[int, int] | None:
        """``(train.cooldown_start, train.cooldown_steps)``, or ``None`` when the run has no cooldown."""
        tc = self.cfg["train"]
        if tc["cooldown_start"] is None or int(tc["cooldown_steps"]) <= 0:
            return None
        return int(tc["cooldown_start"]), int(tc["cooldown_steps"])

    def cooldown_factor(self, step: int) -> float:
        """1 before ``train.cooldown_start``; then falls linearly, 1 - k / cooldown_steps at the k-th step of the
        cooldown (its last step at 1 / cooldown_steps); ``lr_factor`` multiplies it with the cosine schedule
        held at its value at the cooldown's start."""
        cooldown = self.cooldown
        if cooldown is None or step < cooldown[0]:
            return 1.0
        start, n = cooldown
        return max(0.0, 1.0 - (step - start) / n)

    @property
    def last_step(self) -> int:
        """The step training ends at: ``train.max_steps``, or the cooldown's end when that comes first."""
        end = int(self.cfg["train"]["max_steps"])
        return end if self.cooldown is None else min(end, sum(self.cooldown))

    # -- batches -------------------------------------------------------------------------------
    def denoiser_batch(self, rng: np.random.Generator, gen: torch.Generator, n: int, dropout: float,
                       sampler=None) -> dict:
        return self.batches.denoiser_batch(rng, gen, n, dropout, sampler)

    def coordinator_batch(self, rng: np.random.Generator, gen: torch.Generator, n: int, sampler=None) -> dict:
        return self.batches.coordinator_batch(rng, gen, n, sampler)

    def _q_sample(self, x0, t, noise):
        ab = self.alpha_bar.to(x0.device)[t][:, None, None]
        return q_sample_from(x0, noise, ab.sqrt(), (1 - ab).sqrt())

    # -- losses --------------------------------------------------------------------------------
    def denoiser_outputs(self, net, batch: dict):
        """(prediction, target, x0 estimate, x0) on ``self.device``; context frames of x_t are clean."""
        bt = {k: v.to(self.device) for k, v in batch.items()}
        x_t = self._q_sample(bt["x0"], bt["t"], bt["noise"])
        x_t = torch.cat([bt["x0"][:, :CONTEXT], x_t[:, CONTEXT:]], dim=1)
        pred = net(x_t, bt["original"], bt["t"].float(), bt["text"], bt["progress"])
        if self.prediction == "x0":
            target, x0_hat = bt["x0"], pred
        else:
            target = bt["noise"]
            ab = self.alpha_bar.to(self.device)[bt["t"]][:, None, None]
            x0_hat = x0_from_eps_with(x_t, pred, ab.sqrt(), (1 - ab).sqrt())
        return pred, target, x0_hat, bt["x0"]

    def denoiser_loss(self, net, batch: dict) -> torch.Tensor:
        """MSE over the non-context frames; ``train.pelvis_loss_weight`` scales the pelvis channels (0-2) and
        ``train.kept_part_loss_weight`` the channels of the parts each sample's edit kept
        (:func:`kept_channel_weights`), normalised so that the mean weight is 1 (weight 1 is the plain MSE); plus ``train.velocity_loss_weight``
        times the same weighted MSE on the x0 estimate's frame-to-frame differences (the first difference is
        from the last clean context frame, so a window must also join its context smoothly); plus
        ``train.part_loss_weight`` times the part head's BCE (:meth:`part_loss`)."""
        pred, target, x0_hat, x0 = self.denoiser_outputs(net, batch)
        w = float(self.cfg["train"]["pelvis_loss_weight"])
        weight = torch.ones(pred.shape[-1], device=pred.device)
        weight[:3] = w
        kw = float(self.cfg["train"]["kept_part_loss_weight"])
        if kw != 1.0:
            if "parts" not in batch:
                raise ValueError("train.kept_part_loss_weight needs triplets that carry their changed parts")
            weight = weight * kept_channel_weights(batch["parts"].to(pred.device), kw)[:, None, :]
        weight = weight / weight.mean()

        def weighted_mse(a, b):
            return (((a - b) ** 2) * weight).mean()

        loss = weighted_mse(pred[:, CONTEXT:], target[:, CONTEXT:])
        vw = float(self.cfg["train"]["velocity_loss_weight"])
        if vw > 0:
            last_context = x0[:, CONTEXT - 1:CONTEXT]
            loss = loss + vw * weighted_mse(torch.diff(torch.cat([last_context, x0_hat[:, CONTEXT:]], dim=1), dim=1),
                                            torch.diff(x0[:, CONTEXT - 1:], dim=1))
        pw = float(self.cfg["train"]["part_loss_weight"])
        if pw > 0:
            loss = loss + pw * self.part_loss(self.denoiser, batch)[0]
        return loss

    def part_loss(self, den: Denoiser, batch: dict):
        """(BCE, accuracy) of the part head on the rows whose instruction was kept (not dropped for CFG)."""
        text = batch["text"].to(self.device)
        parts = batch["parts"].to(self.device)
        kept = text.abs().sum(-1) > 0
        if not bool(kept.any()):
            zero = text.sum() * 0.0
            return zero, zero
        logits = den.part_logits(text[kept])
        loss = F.binary_cross_entropy_with_logits(logits, parts[kept])
        acc = ((logits > 0).float() == parts[kept]).float().mean()
        return loss, acc

    def coordinator_loss(self, net, batch: dict):
        bt = {k: v.to(self.device) for k, v in batch.items()}
        logit = net(self._q_sample(bt["x0"], bt["t"], bt["noise"]), bt["t"].float())
        loss = F.binary_cross_entropy_with_logits(logit, bt["label"])
        acc = ((logit > 0).float() == bt["label"]).float().mean()
        return loss, acc

    # -- one step ------------------------------------------------------------------------------
    def step(self) -> dict:
        tc = self.cfg["train"]
        s = self.step_count
        batches = self.batch_source(s)          # data and noise from generators seeded by (seed, rank, s)
        torch.manual_seed(_step_seed(tc["seed"], self.rank, s, 2))      # dropout inside the networks
        factor = self.lr_factor(s)
        out = {"step": s + 1, "batch_size": int(tc["batch_size"])}
        if self.train_denoiser:
            for g in self.opt.param_groups:
                g["lr"] = tc["lr"] * factor
            self.den_train.train()
            loss = self.denoiser_loss(self.den_train, batches["denoiser"])
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if tc["grad_clip"] > 0:
                torch.nn.utils.clip_grad_norm_(self.denoiser.parameters(), tc["grad_clip"])
            self.opt.step()
            if self.ema is not None:
                with torch.no_grad():
                    d = min(tc["ema_decay"], (1 + s) / (10 + s))
                    for pe, p in zip(self.ema.parameters(), self.denoiser.parameters()):
                        pe.lerp_(p, 1 - d)
            out.update(loss=float(loss.detach()), lr=tc["lr"] * factor)
        if batches["coordinator"] is not None:
            for g in self.coord_opt.param_groups:
                g["lr"] = tc["coordinator_lr"] * factor
            self.coord_train.train()
            closs, acc = self.coordinator_loss(self.coord_train, batches["coordinator"])
            self.coord_opt.zero_grad(set_to_none=True)
            closs.backward()
            if tc["grad_clip"] > 0:
                torch.nn.utils.clip_grad_norm_(self.coordinator.parameters(), tc["grad_clip"])
            self.coord_opt.step()
            out.update(coord_loss=float(closs.detach()), coord_acc=float(acc), coord_lr=tc["coordinator_lr"] * factor)
        self.step_count += 1
        return out

    # -- validation ----------------------------------------------------------------------------
    def _validation_batches(self) -> dict:
        if self._val_cache is None:
            tc = self.cfg["train"]
            n = tc["val_size"]
            rng = np.random.default_rng([tc["seed"], 7919])
            gen = torch.Generator().manual_seed(tc["seed"] + 7919)
            den = None
            if self.train_denoiser:            # a frozen denoiser's validation loss cannot change
                den = self.denoiser_batch(rng, gen, n, dropout=0.0, sampler=self.data.triplets_val)
                den["t"] = torch.linspace(0, self.schedule.num_steps - 1, n).round().long()   # every noise level
            coord = self.coordinator_batch(rng, gen, n, sampler=self.data.coordinator_val)
            coord["t"] = torch.zeros_like(coord["t"])                       # clean windows, as the sampler asks
            self._val_cache = {"denoiser": den, "coordinator": coord}
        return self._val_cache

    @torch.no_grad()
    def validate(self) -> dict:
        """Validation: x0-space MSE (clamped x0 estimate, frames 2-15) of the raw and EMA denoisers over
        all noise levels, and the same estimates' mean keypoint error in centimetres (``val_x0_cm*``) (skipped with ``train.only = "coordinator"``), and the coordinator's loss and
        accuracy on clean held-out windows (``t = 0``, as the sampler queries it)."""
        batches = self._validation_batches()
        out = {}
        for name, net in [("val_x0_mse", self.denoiser), ("val_x0_mse_ema", self.ema)]:
            if net is None or batches["denoiser"] is None:
                continue
            net.eval()
            _, _, x0_hat, x0 = self.denoiser_outputs(net, batches["denoiser"])
            x0_hat = torch.cat([x0[:, :CONTEXT], x0_hat.clamp(-1, 1)[:, CONTEXT:]], dim=1)
            out[name] = float(F.mse_loss(x0_hat[:, CONTEXT:], x0[:, CONTEXT:]))
            # the same estimate in metres (mean keypoint distance, cm): comparable across normalisers. Whole
            # windows are decoded (a velocity layout integrates from frame 0), frames 2-15 compared
            dec = self.data.normalizer.decode
            err = np.linalg.norm(dec(x0_hat.cpu().numpy()) - dec(x0.cpu().numpy()), axis=-1)[:, CONTEXT:]
            out[name.replace("x0_mse", "x0_cm")] = float(100.0 * err.mean())
            # root: the pelvis's canonical path alone (cm)
            out[name.replace("x0_mse", "root_cm")] = float(100.0 * err[..., 0].mean())
            if net.part_head is not None and "parts" in batches["denoiser"]:
                _, acc = self.part_loss(net, batches["denoiser"])
                out[name.replace("x0_mse", "part_acc")] = float(acc)
        if self.coordinator_enabled:
            self.coordinator.eval()
            loss, acc = self.coordinator_loss(self.coordinator, batches["coordinator"])
            out.update(val_coord_loss=float(loss), val_coord_acc=float(acc))
        return out

    # -- checkpoints ---------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "config": self.cfg,
            "denoiser": (self.ema or self.denoiser).state_dict(),
            "denoiser_train": self.denoiser.state_dict(),
            "coordinator": self.coordinator.state_dict(),
            "normalizer": self.data.normalizer.to_dict(),
            "step": self.step_count,
            "elapsed_minutes": self.minutes(),
            "optimizer": self.opt.state_dict(),
            "coordinator_optimizer": self.coord_opt.state_dict(),
            "rng": {"scheme": "per-step generators seeded by (seed, rank, step)", "seed": self.cfg["train"]["seed"]},
            "history": self.history,
            "init_from": self.init_from,
        }

    def load_state(self, ck: dict) -> None:
        self.denoiser.load_state_dict(ck["denoiser_train"])
        if self.ema is not None:
            self.ema.load_state_dict(ck["denoiser"])
        self.coordinator.load_state_dict(ck["coordinator"])
        self.opt.load_state_dict(ck["optimizer"])
        self.coord_opt.load_state_dict(ck["coordinator_optimizer"])
        self.step_count = int(ck["step"])
        self.minutes_before = float(ck.get("elapsed_minutes", 0.0))
        self.run_start = time.monotonic()
        self.history = list(ck.get("history", []))
        self.init_from = ck.get("init_from")

    def load_init(self, ck: dict, path: Path | str, coordinator: bool = True) -> None:
        """Start from another run's weights (``--init-from``): denoiser (optimised + EMA), its optimiser
        state and (``coordinator=True``) the coordinator; the coordinator's optimiser, the step count and
        the history start afresh. The caller checks that the architectures match (:func:`architecture`)
        or that ours grows theirs (:func:`grows`): then the new modules start at their initial values
        (zero modulation: the same function) and the optimiser starts afresh. A compact state (its EMA
        weights for both copies, no optimiser) starts the optimiser afresh too."""
        compact = ck.get("format") == COMPACT_FORMAT
        theirs = architecture(ck["config"])["model"]
        grown = theirs != architecture(self.cfg)["model"]
        if compact or grown:
            self._load_denoiser_weights({k: v.float() for k, v in ck["denoiser"].items()},
                                        new_blocks=range(int(theirs["n_layers"]), int(self.cfg["model"]["n_layers"])))
        else:
            self.denoiser.load_state_dict(ck["denoiser_train"])
            if self.ema is not None:
                self.ema.load_state_dict(ck["denoiser"])
            self.opt.load_state_dict(ck["optimizer"])
        if coordinator:
            self.coordinator.load_state_dict({k: v.float() for k, v in ck["coordinator"].items()})
        self.init_from = {"path": str(path), "step": int(ck["step"]),
                          "elapsed_minutes": float(ck.get("elapsed_minutes", 0.0))}
        if grown:
            self.init_from["grown_from"] = theirs
            self.init_from["version"] = model_version_of(ck)

    def _load_denoiser_weights(self, weights: dict, new_blocks: range = range(0)) -> None:
        """Denoiser weights into the optimised and the EMA copy; only new modules may be missing (a part
        head, the zero-initialised modulation of :attr:`DenoiserConfig.adaptive_norm`, or the blocks
        ``new_blocks`` of a deeper network, which start as identities: :meth:`Block.zero_residual`)."""
        missing, unexpected = self.denoiser.load_state_dict(weights, strict=False)

        def new(key: str) -> bool:
            block = _BLOCK_KEY.match(key)
            return (key.startswith("part_head.") or bool(GROWN_KEY.search(key))
                    or (block is not None and int(block.group(1)) in new_blocks))

        if unexpected or not all(new(k) for k in missing):
            raise SystemExit(f"the starting weights do not fit this denoiser (missing {missing}, unexpected "
                             f"{unexpected}); check model.* in the config")
        for i in new_blocks:
            self.denoiser.blocks[i].zero_residual()
        if self.ema is not None:
            self.ema.load_state_dict(self.denoiser.state_dict())

    def load_exported(self, folder: Path | str) -> None:
        """Start from exported ONNX weights (``folder/denoiser.onnx``, e.g. the shipped ones): the denoiser's
        parameters (:mod:`exporter.onnx_import`, parity-checked); a new part head, the coordinator, the
        optimiser moments and the step count start afresh."""
        from exporter.onnx_import import denoiser_state_from_onnx
        from motionrefit_addon.core.weights import load_manifest

        folder = Path(folder)
        manifest = load_manifest(folder, required=("denoiser",))
        base = {k: v for k, v in self.cfg["model"].items() if k != "part_head"}
        weights = denoiser_state_from_onnx(manifest.files["denoiser"].path, DenoiserConfig.from_dict(base))
        self._load_denoiser_weights(weights)
        self.init_from = {"path": str(folder), "model_version": manifest.model_version}

    def compact_state(self) -> dict:
        """The small state training resumes from on another machine (:func:`save_compact_state`): the EMA
        denoiser and the coordinator in float16, step, minutes, history; no optimiser moments (a resume
        repeats the warm-up instead). About 2 bytes per parameter (7 MB for the 3.6 M-parameter denoiser)."""
        return compact_state_of(self.state())

    def load_compact(self, ck: dict) -> None:
        if ck.get("format") != COMPACT_FORMAT:
            raise SystemExit(f"not a compact training state (format {ck.get('format')!r}, expected {COMPACT_FORMAT!r})")
        self._load_denoiser_weights({k: v.float() for k, v in ck["denoiser"].items()})
        self.coordinator.load_state_dict({k: v.float() for k, v in ck["coordinator"].items()})
        self.step_count = int(ck["step"])
        self.minutes_before = float(ck.get("elapsed_minutes", 0.0))
        self.run_start = time.monotonic()
        self.history = list(ck.get("history", []))
        self.init_from = ck.get("init_from")
        self.warm_restart_at = self.step_count


def save_checkpoint(state: dict, out_dir: Path) -> Path:
    """Write ``out_dir/last.pt`` atomically.

    Format: ``config`` (the full config: model, coordinator, diffusion, data, train, sampler),
    ``denoiser`` (state_dict to export: the EMA weights when ``train.ema_decay > 0``),
    ``denoiser_train`` (the optimised weights), ``coordinator`` (state_dict), ``normalizer``
    (``{"lo", "hi"}``), ``step``, ``optimizer`` / ``coordinator_optimizer`` (AdamW states), ``rng``
    (how the per-step generators are seeded), ``history`` (the logged metrics)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "last.pt"
    tmp = out_dir / "last.pt.tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: Path | str) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


COMPACT_FORMAT = "motionrefit-compact-state-1"


def compact_state_of(ck: dict) -> dict:
    """The compact state (:meth:`Trainer.compact_state`) of a full checkpoint ``ck`` (:meth:`Trainer.state`,
    a ``last.pt``): its exported (EMA) denoiser and its coordinator in float16, step, minutes, history."""
    def half(sd):
        return {k: v.detach().to(torch.float16).cpu() for k, v in sd.items()}

    return {"format": COMPACT_FORMAT, "config": ck["config"], "denoiser": half(ck["denoiser"]),
            "coordinator": half(ck["coordinator"]), "normalizer": ck["normalizer"], "step": ck["step"],
            "elapsed_minutes": ck["elapsed_minutes"], "history": ck["history"], "init_from": ck["init_from"]}


def save_compact_state(state: dict, path: Path | str) -> Path:
    """Write :meth:`Trainer.compact_state` to ``path`` atomically (the file committed between sessions)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


@dataclass
class TrainedModel:
    """A checkpoint's networks (eval mode) with what the sampler needs alongside them."""

    denoiser: Denoiser
    coordinator: Coordinator | None   # None when the run had the coordinator off
    config: dict
    normalizer: Normalizer
    schedule: NoiseSchedule
    prediction: str
    step: int


def load_trained(path: Path | str, device: str = "cpu") -> TrainedModel:
    """Load ``last.pt`` (or any checkpoint of :func:`save_checkpoint`'s format) for sampling/export;
    the denoiser gets the ``denoiser`` weights (EMA when enabled)."""
    ck = load_checkpoint(path)
    cfg = merge_config(ck["config"])
    den = Denoiser(denoiser_config(cfg))
    den.load_state_dict(ck["denoiser"])
    coord = None
    if cfg["coordinator"]["enabled"]:
        coord = Coordinator(coordinator_config(cfg))
        coord.load_state_dict(ck["coordinator"])
        coord = coord.to(device).eval()
    return TrainedModel(den.to(device).eval(), coord, cfg, Normalizer.from_dict(ck["normalizer"]),
                        NoiseSchedule.from_dict(cfg["diffusion"]), cfg["diffusion"]["prediction"], int(ck["step"]))


def plot_history(history: list[dict], path: Path) -> None:
    """Loss curves: training loss (smoothed), validation x0 MSE, coordinator loss/accuracy."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [h for h in history if "loss" in h]
    val = [h for h in history if "val_x0_mse" in h]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        steps = np.array([h["step"] for h in train])
        loss = np.array([h["loss"] for h in train])
        k = max(1, len(loss) // 50)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        axes[0].plot(steps[k - 1:], smooth, label="train loss")
    for key in ("val_x0_mse", "val_x0_mse_ema"):
        pts = [(h["step"], h[key]) for h in val if key in h]
        if pts:
            axes[0].plot(*zip(*pts), marker="o", label=key)
    axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    if axes[0].lines:
        axes[0].legend()
    axes[0].set_title("denoiser")
    for key in ("coord_loss", "val_coord_loss", "val_coord_acc"):
        pts = [(h["step"], h[key]) for h in history if key in h]
        if pts:
            axes[1].plot(*zip(*pts), label=key)
    axes[1].set_xlabel("step")
    if axes[1].lines:
        axes[1].legend()
    axes[1].set_title("coordinator")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------
def _distributed() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def train(cfg: dict, out_dir: Path | str, *, device: str = "cpu", resume: bool = False,
          data: TrainingData | None = None, embed: Callable[[list[str]], np.ndarray] | None = None,
          stop_after_steps: int | None = None, init_from: Path | str | None = None,
          state_file: Path | str | None = None, init_weights: Path | str | None = None,
          pack: Path | str | None = None, run_minutes: float | None = None,
          worker_embed: Callable[[], Callable] | None = None,
          log: Callable[[str], None] = print) -> dict:
    """Train per ``cfg`` (a merged config) into ``out_dir``; returns the final state dict.

    Where the run starts, first that applies: ``resume`` and ``out_dir/last.pt`` exists (exact resume:
    optimiser, EMA, step); ``state_file`` exists (the compact state another machine or session left, see
    :meth:`Trainer.compact_state`: weights, step and history, optimiser afresh with a repeated warm-up);
    ``init_from`` (a checkpoint); ``init_weights`` (an exported weights folder, e.g. the shipped one); else
    from scratch. ``state_file`` is also rewritten at every checkpoint, so training accumulates across
    sessions by committing that one file.

    ``data`` / ``embed`` default to the real samplers and the shipped text encoder.
    ``stop_after_steps`` ends this run early (checkpoint saved), like an interruption.
    ``init_from``: a checkpoint (same architecture) whose denoiser, coordinator and normaliser the run
    starts from (see :meth:`Trainer.load_init`); with ``train.only = "coordinator"`` this fine-tunes the
    coordinator and writes the denoiser unchanged. ``resume`` from ``out_dir/last.pt`` takes precedence.

    ``pack``: load the real samplers (and any instruction-embedding table) from a corpus pack
    (:mod:`models.data.pack`) instead of ``cache/``. ``run_minutes``: stop this run (checkpoint saved)
    after that many wall-clock minutes from the call, start-up included (``train.max_minutes`` counts the
    minutes of every resumed run together). With ``train.workers > 0`` the step batches are built by that
    many DataLoader processes (:class:`LoaderBatches`; the same batches as in-process); ``worker_embed``
    makes each worker's instruction embedder (default :class:`WorkerEmbeddings`, the shipped encoder on one
    thread, or ``lambda: embed`` when ``embed`` is given)."""
    call_start = time.monotonic()
    out_dir = Path(out_dir)
    init_ck = None
    if init_from is not None and not (resume and (out_dir / "last.pt").is_file()):
        init_ck = load_checkpoint(init_from)
        theirs, ours = architecture(init_ck["config"]), architecture(cfg)
        fresh_coordinator = theirs["coordinator"] != ours["coordinator"]
        theirs.pop("coordinator"), ours.pop("coordinator")
        if (theirs != ours and not grows(theirs, ours)) or (fresh_coordinator and cfg["train"]["only"] != "coordinator"):
            raise SystemExit(f"--init-from {init_from} has a different model/coordinator/diffusion/data config "
                             "than this run (a different coordinator network is allowed only with "
                             "--set train.only=coordinator, a different model only by switching on "
                             f"{', '.join(GROWTH_OPTIONS)} or adding blocks); leave out --config to use the "
                             "checkpoint's own config")
        if data is not None:
            data = dataclasses.replace(data, normalizer=Normalizer.from_dict(init_ck["normalizer"]))
    rank, world_size = _distributed()
    tc = cfg["train"]
    if world_size > 1:
        import torch.distributed as dist
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    dev = torch.device(device)
    if device == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("--device cuda given but torch sees no CUDA device; use --device cpu")
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(dev)
    if tc["threads"]:
        torch.set_num_threads(int(tc["threads"]))
    if data is None:
        data = real_training_data(cfg, pack=pack)
        if init_ck is not None:
            data.normalizer = Normalizer.from_dict(init_ck["normalizer"])
    text_table = None
    if pack is not None and embed is None:
        from .data.pack import load_pack
        text_table = load_pack(pack).text_table()
    own_embed = embed is None                 # the shipped encoder: each worker opens its own session
    if embed is None and tc["only"] == "coordinator":
        def embed(texts):
            raise RuntimeError("train.only='coordinator' does not embed instructions")
    if embed is None:
        from .text_cache import InstructionEmbeddings
        # a run from a pack reads and writes nothing of cache/ (a lent machine keeps nothing anyway)
        embed = InstructionEmbeddings.shipped(threads=max(int(tc["threads"] or 1), 1),
                                              **({"cache_dir": None} if pack is not None else {}))
        if text_table is not None:
            embed.add(*text_table)
    if worker_embed is None:
        worker_embed = WorkerEmbeddings(table=text_table) if own_embed and tc["only"] == "all" else (lambda: embed)
    trainer = Trainer(cfg, data, embed, dev, rank, world_size)
    ck_path = out_dir / "last.pt"
    if resume and ck_path.is_file():
        ck = load_checkpoint(ck_path)
        # the train section (time limits, logging) and the sampler defaults may change on resume
        if architecture(ck["config"]) != architecture(cfg):
            raise SystemExit(f"{ck_path} was trained with a different model/data config; use another --out "
                             "or the checkpoint's own config")
        trainer.load_state(ck)
        log(f"resumed from {ck_path} at step {trainer.step_count}")
    elif state_file is not None and Path(state_file).is_file():
        ck = load_checkpoint(state_file)
        if architecture(ck["config"]) != architecture(cfg):
            raise SystemExit(f"{state_file} was trained with a different model/data config; use the config it "
                             "records (torch.load(...)['config']) or another --state file")
        trainer.load_compact(ck)
        log(f"continued from the compact state {state_file} at step {trainer.step_count} "
            f"({trainer.minutes_before:.0f} training minutes before; optimiser moments afresh, warm-up repeated)")
    elif resume and init_ck is None and init_weights is None:
        log(f"--resume: no {ck_path} yet, starting from scratch")
    if trainer.step_count == 0 and init_ck is None and init_weights is not None:
        trainer.load_exported(init_weights)
        log(f"initialised the denoiser from the exported weights {init_weights} "
            f"(model_version {trainer.init_from['model_version']}); part head, coordinator and optimiser afresh")
    if trainer.step_count == 0 and init_ck is not None:
        trainer.load_init(init_ck, init_from, coordinator=not fresh_coordinator)
        log(f"initialised from {init_from} (step {init_ck['step']}); training "
            f"{'only the coordinator' if tc['only'] == 'coordinator' else 'both networks'}"
            f"{' (a new coordinator network, from scratch)' if fresh_coordinator else ''}")
    if rank == 0:
        log(f"denoiser {count_parameters(trainer.denoiser) / 1e6:.2f} M params, coordinator "
            f"{count_parameters(trainer.coordinator) / 1e6:.2f} M ({'on' if trainer.coordinator_enabled else 'off'}), "
            f"prediction {trainer.prediction}, batch {tc['batch_size']} x {world_size} rank(s), device {dev}")

    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old_handlers = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old_handlers[sig] = signal.signal(sig, on_signal)
        except ValueError:            # not the main thread
            pass

    bar = None
    if rank == 0 and tc["progress_bar"]:
        from tqdm import tqdm
        bar = tqdm(total=trainer.last_step, initial=trainer.step_count, desc="train", dynamic_ncols=True, file=sys.stderr)
    def save_all() -> None:
        """The checkpoint (and compact state), loss plot and text-embedding table; rank 0 only."""
        if rank != 0:
            return
        save_checkpoint(trainer.state(), out_dir)
        if state_file is not None:
            save_compact_state(trainer.compact_state(), state_file)
        plot_history(trainer.history, out_dir / "loss.png")
        if hasattr(embed, "save"):
            embed.save()

    loader = None
    if int(tc["workers"]) > 0 and trainer.step_count < tc["max_steps"]:
        loader = LoaderBatches(trainer.batches, trainer.step_count, tc["max_steps"], int(tc["workers"]),
                               prefetch_factor=int(tc["prefetch_factor"]), pin_memory=dev.type == "cuda",
                               embed_factory=worker_embed)
        trainer.batch_source = loader
        if rank == 0:
            log(f"step batches from {tc['workers']} DataLoader worker processes")
    start = time.monotonic()
    steps_this_run = 0
    log_file = None
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        log_file = open(out_dir / "log.jsonl", "a")
    reason = "max_steps" if trainer.last_step == tc["max_steps"] else "end of the cooldown"
    try:
        while trainer.step_count < trainer.last_step:
            t0 = time.monotonic()
            metrics = trainer.step()
            steps_this_run += 1
            metrics["step_seconds"] = time.monotonic() - t0
            s = trainer.step_count
            record = None
            if s % tc["log_every"] == 0 or s == 1:
                record = dict(metrics)
            if s % tc["val_every"] == 0 or s == trainer.last_step:
                record = {**(record or metrics), **trainer.validate()}
                if rank == 0:
                    log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))
            if record is not None:
                trainer.history.append(record)
                if log_file:
                    log_file.write(json.dumps(record) + "\n")
                    log_file.flush()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(**({"loss": f"{metrics['loss']:.4f}"} if "loss" in metrics else {}),
                                **({"c_acc": f"{metrics['coord_acc']:.2f}"} if "coord_acc" in metrics else {}))
            want_stop = 0
            if tc["max_minutes"] and trainer.minutes() >= tc["max_minutes"]:
                want_stop, reason = 1, f"wall-clock limit {tc['max_minutes']} min"
            if stop["signal"] is not None:
                want_stop, reason = 1, f"signal {stop['signal']}"
            if stop_after_steps is not None and steps_this_run >= stop_after_steps:
                want_stop, reason = 1, "stop_after_steps"
            if run_minutes and (time.monotonic() - call_start) / 60 >= run_minutes:
                want_stop, reason = 1, f"this run's wall-clock limit {run_minutes} min"
            if world_size > 1:                   # every rank stops at the same step
                import torch.distributed as dist
                flag = torch.tensor([want_stop], device=dev)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                want_stop = int(flag.item())
            if want_stop or s % tc["checkpoint_every"] == 0:
                save_all()
            if want_stop:
                break
        else:
            save_all()
    finally:
        if loader is not None:
            loader.close()
            trainer.batch_source = trainer.batches.step_batches
        if bar is not None:
            bar.close()
        if log_file:
            log_file.close()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    if rank == 0:
        rate = (time.monotonic() - start) / max(steps_this_run, 1)
        log(f"stopped at step {trainer.step_count} ({reason}); {steps_this_run} steps this run, "
            f"{rate:.3f} s/step; checkpoint {ck_path}")
    if world_size > 1:
        import torch.distributed as dist
        dist.barrier()
    return trainer.state()


def main(argv: list[str] | None = None, *, data: TrainingData | None = None,
         embed: Callable[[list[str]], np.ndarray] | None = None) -> dict:
    """The command line; returns the final training state (see :func:`save_checkpoint`)."""
    ap = argparse.ArgumentParser(prog="python -m models.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=None,
                    help="JSON config (sections model, coordinator, diffusion, data, train, sampler); "
                         "optional with --init-from (default: that checkpoint's config)")
    ap.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                    help="start from this last.pt (denoiser, coordinator, normaliser); with "
                         "--set train.only=coordinator only the coordinator trains (fine-tuning)")
    ap.add_argument("--out", default=None, help="output folder (default checkpoints/<config name>)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--resume", action="store_true", help="continue from OUT/last.pt if it exists")
    ap.add_argument("--state", default=None, metavar="FILE",
                    help="compact training state (float16 weights, step, history; ~7 MB): continue from it when "
                         "OUT/last.pt is absent (another machine or session), rewrite it at every checkpoint")
    ap.add_argument("--compact", default=None, metavar="CHECKPOINT",
                    help="only write the compact state of this last.pt to --state and exit (e.g. the end of a "
                         "branch run that was not given --state)")
    ap.add_argument("--init-weights", default=None, metavar="DIR",
                    help="start the denoiser from an exported weights folder (e.g. motionrefit_addon/weights) "
                         "when there is nothing to resume from")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (overrides train.threads)")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="override train.max_minutes (the minutes of all resumed runs together)")
    ap.add_argument("--run-steps", type=int, default=None,
                    help="stop this run after that many steps (checkpoint saved), e.g. a branch of a long run")
    ap.add_argument("--run-minutes", type=float, default=None,
                    help="stop this run after that many wall-clock minutes, start-up included (e.g. a GPU lease)")
    ap.add_argument("--pack", default=None, metavar="FILE",
                    help="corpus pack (python -m models.data pack) to train from instead of cache/")
    ap.add_argument("--workers", type=int, default=None,
                    help="DataLoader worker processes for the step batches (overrides train.workers)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON",
                    help="override one config value, e.g. --set diffusion.prediction='\"eps\"' "
                         "--set coordinator.enabled=false (repeatable)")
    args = ap.parse_args(argv)
    if args.compact is not None:
        if args.state is None:
            ap.error("--compact needs --state FILE (where to write the compact state)")
        compact = compact_state_of(load_checkpoint(args.compact))
        save_compact_state(compact, args.state)
        print(f"wrote the compact state of {args.compact} (step {compact['step']}) to {args.state}")
        return compact
    if args.config is None and args.init_from is None:
        ap.error("give --config (or --init-from CHECKPOINT to reuse that checkpoint's config)")
    if args.config is not None:
        with open(args.config) as f:
            raw = json.load(f)
    else:
        raw = copy.deepcopy(load_checkpoint(args.init_from)["config"])
    for item in args.set:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot:
            ap.error(f"--set expects SECTION.KEY=JSON_VALUE, got {item!r}")
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            parsed = value                     # a bare string, e.g. --set diffusion.prediction=eps
        raw.setdefault(section, {})[name] = parsed
    cfg = merge_config(raw)
    if args.threads is not None:
        cfg["train"]["threads"] = args.threads
    if args.max_minutes is not None:
        cfg["train"]["max_minutes"] = args.max_minutes
    if args.workers is not None:
        cfg["train"]["workers"] = args.workers
    if args.out:
        out = Path(args.out)
    elif args.config:
        out = REPO / "checkpoints" / Path(args.config).stem
    else:
        ap.error("--init-from needs --out (a new folder: the source checkpoint is never overwritten)")
    if args.init_from and Path(args.init_from).resolve() == (out / "last.pt").resolve():
        ap.error("--out must differ from the --init-from checkpoint's folder")
    state = train(cfg, out, device=args.device, resume=args.resume, data=data, embed=embed,
                  init_from=args.init_from, state_file=args.state, init_weights=args.init_weights,
                  pack=args.pack, run_minutes=args.run_minutes, stop_after_steps=args.run_steps)
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        import torch.distributed as dist
        dist.destroy_process_group()
    return state


if __name__ == "__main__":
    main()
