"""Speed of WCM training and inference, measured side by side in one run on this machine.

    python benchmarks/speed.py [--quick] [--json PATH] [--compile] [--only chunked frozen vla latency paper loader gpu] [--profile] [--device cuda]

1. Training windows per second, data loading included. A training window is K frames of
   history with a value target and a next-latent target (K+1 frames). Chunked samples
   (chunk_size=8: each frame of the chunk decoded and encoded once) vs naive per-window samples
   (chunk_size=1: K+1 frames decoded and encoded for each window), K=3, on a generated dataset.
2. Per-step critic latency for control loops: the streaming critic (encodes one new frame per
   env) vs naive re-encoding of K frames vs a single-frame critic, at batch 1 and 16.
3. Peak memory (max RSS) of each measurement; every measurement runs in its own fresh process.
4. `paper`: the critic at the paper's size (`PAPER`: a 384-d, 4-layer ViT at 224 px, a 384-d,
   6-layer trunk, K=3, a CLIP text encoder, batch 8): training targets/s and peak memory per
   target for chunk_size 1 (the per-window path), 8, 16 and 32; `compute_reward` and
   `StreamingCritic.step` against their own parts timed alone in the same process; and the levers
   (channels-last, torch.compile, bf16 autocast) on the frame encoders' training step and on the
   streaming step. `--profile` prints where one training step and one inference step go.
5. `loader`: samples/s of `LeRobotDataset.__getitem__` on a state-only MetaWorld buffer with the
   off-policy benchmark's windows (ACT's action chunk of 10, a critic's K=3 frames), through
   LeRobot 0.6.1's window query and through `compat.read_windows_directly` (the same tensors,
   without `datasets.Column`'s feature copies), alternated in one process.
6. `gpu` (only when named, with `--device`, default cuda): the issue's full-size critic (`FULL`: a
   ViT-B/16 tower per frame, the paper's trunk) streaming one frame per env at batch 1 and 64, fp32 and
   bf16 autocast, against the paper's 10 Hz control period.

The cached-latent vs image-input comparisons train the same chunked critic with a frozen
pretrained-size tower (ViT-S/16 at 224 px, random weights: nothing can be downloaded here, and
speed does not depend on the weights' values) once on the images and once on the copy written by
`lerobot-wcm cache-latents`, and the same for the prefix of a small π0.5 (random weights, built with
the test suite's shrinker in tests/tiny_models.py at 224 px, a 4-layer 192-d SigLIP and a 4-layer
256-d Gemma: a real π0.5's prefix is about 100x that and does not fit a CPU benchmark; the ratio
grows with the prefix's cost).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

CRITIC = {"text_encoder": None, "device": "cpu"}


def make_data(root: Path, episodes_per_kind: int, image_size: int) -> Path:
    from lerobot_wcm.data.datagen.toy import ToyGenConfig, generate
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    raw = generate(ToyGenConfig(output_dir=root / "raw", episodes_per_kind=episodes_per_kind, image_size=image_size))
    return label_returns(LabelReturnsConfig(dataset=DatasetSource("bench/toy", str(raw)), output_dir=root / "labelled"))


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def train_rate(
    data: str, chunk_size: int, steps: int, batch_size: int, critic_kw: dict | None = None, num_workers: int = 0
) -> dict:
    """Training windows per second, through LeRobotDataset + DataLoader as lerobot-train does.

    Also where the time of a step goes (`phases`, seconds per step): loading, preprocessing, the
    forward's parts (timed by forward hooks on the critic's modules; `forward_rest` is the value
    head, the losses and the window plumbing), backward and the optimizer.
    """
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    import lerobot_policy_wcm  # noqa: F401  the plugin's entry point, as lerobot-train imports it (compat workarounds)
    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
    from lerobot_wcm.critic.processor_wcm import make_wcm_pre_post_processors

    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata("bench", root=data)
    cfg = WCMConfig(chunk_size=chunk_size, **{**CRITIC, **(critic_kw or {})})
    critic = WCMRewardModel(cfg, dataset_meta=meta).train()
    pre, _ = make_wcm_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("bench", root=data, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    loader_kw = {"batch_size": batch_size, "shuffle": True, "drop_last": True, "num_workers": num_workers}
    loader_kw |= {"persistent_workers": True} if num_workers else {}
    epochs = torch.utils.data.DataLoader(ds, **loader_kw)

    def batches():  # endless, like lerobot-train's cycling loader
        while True:
            yield from epochs

    loader = batches()
    opt = torch.optim.AdamW(critic.get_optim_params(), lr=1e-4)
    k = cfg.n_obs_steps
    model = critic.model
    hooked = {"encoder": model.obs_encoder, "language": model.language, "trunk": model.trunk,
              "world_head": model.world_head, "sigreg": model.sigreg}  # fmt: skip
    spent = hook_timers({name: m for name, m in hooked.items() if m is not None})

    def one_step() -> int:
        t0 = time.perf_counter()
        raw = next(loader)
        t1 = time.perf_counter()
        batch = pre(raw)
        t2 = time.perf_counter()
        loss, _ = critic.forward(batch)
        t3 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t4 = time.perf_counter()
        opt.step()
        t5 = time.perf_counter()
        for name, dt in (("load", t1 - t0), ("preprocess", t2 - t1), ("forward", t3 - t2), ("backward", t4 - t3), ("optimizer", t5 - t4)):
            spent[name] = spent.get(name, 0.0) + dt
        # Windows with both targets: the last frame and its successor exist.
        valid = ~batch[f"{cfg.state_key}_is_pad"]
        return int((valid[:, k - 1 : -1] & valid[:, k:]).sum())

    one_step()  # warm-up
    spent.update(dict.fromkeys(spent, 0.0))
    start, windows = time.perf_counter(), 0
    for _ in range(steps):
        windows += one_step()
    elapsed = time.perf_counter() - start
    phases = {name: s / steps for name, s in spent.items()}
    phases["forward_rest"] = phases.pop("forward") - sum(phases[name] for name in hooked if name in phases)
    return {"windows_per_s": windows / elapsed, "s_per_step": elapsed / steps, "peak_mb": _peak_mb(),
            "windows_per_step": windows / steps, "phases": phases}  # fmt: skip


def make_state_buffer(root: Path, episodes_per_kind: int) -> Path:
    """A labelled state-only MetaWorld buffer like the off-policy benchmark's (its columns and fps)."""
    from lerobot_wcm.data.datagen.metaworld import MetaWorldGenConfig, generate
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    cfg = MetaWorldGenConfig(output_dir=root / "raw", repo_id="bench/state", tasks=["push-v3"],
                             episodes_per_kind=episodes_per_kind, obs_type="state", demo_noise=[1.0])  # fmt: skip
    raw = generate(cfg)
    return label_returns(LabelReturnsConfig(dataset=DatasetSource("bench/state", str(raw)), output_dir=root / "labelled"))


def loader_rate(data: str, samples: int, reps: int) -> dict:
    """`LeRobotDataset.__getitem__` samples/s with LeRobot's window query (`stock`) and ours
    (`direct`), alternated `reps` times over the same shuffled indices, so both see the same load."""
    import random

    import torch
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.compat import read_windows_directly

    read_windows_directly()
    direct = dataset_reader.DatasetReader._query_hf_dataset
    queries = {"stock": direct.__wrapped__, "direct": direct}
    dt = 1 / LeRobotDatasetMetadata("bench", root=data).fps
    ds = LeRobotDataset("bench", root=data, delta_timestamps={"action": [i * dt for i in range(10)],
                                                              "observation.state": [-2 * dt, -dt, 0.0]})  # fmt: skip
    order = random.Random(0).sample(range(len(ds)), min(samples, len(ds)))
    rates: dict[str, list[float]] = {name: [] for name in queries}
    items: dict[str, dict] = {}
    try:
        for _ in range(reps):
            for name, query in queries.items():
                dataset_reader.DatasetReader._query_hf_dataset = query
                start = time.perf_counter()
                for i in order:
                    ds[i]
                rates[name].append(len(order) / (time.perf_counter() - start))
                items[name] = ds[order[0]]
    finally:
        dataset_reader.DatasetReader._query_hf_dataset = direct
    same = all(torch.equal(items["stock"][k], items["direct"][k]) for k in ("action", "observation.state"))
    return {"stock_samples_per_s": statistics.median(rates["stock"]), "direct_samples_per_s": statistics.median(rates["direct"]),
            "per_rep": rates, "samples": len(order), "frames": len(ds), "same_tensors": same, "peak_mb": _peak_mb()}  # fmt: skip


def hook_timers(modules: dict) -> dict[str, float]:
    """Seconds spent inside each module's forward, accumulated into the returned dict (forward hooks)."""
    spent = dict.fromkeys(modules, 0.0)
    started: dict[str, float] = {}
    for name, module in modules.items():
        module.register_forward_pre_hook(lambda _m, _a, n=name: started.__setitem__(n, time.perf_counter()))
        module.register_forward_hook(lambda _m, _a, _o, n=name: spent.__setitem__(n, spent[n] + time.perf_counter() - started[n]))
    return spent


def latency(data: str, mode: str, n_envs: int, steps: int, compile: bool = False) -> dict:
    """Mean seconds per control step for `n_envs` envs."""
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
    from lerobot_wcm.critic.streaming import StreamingCritic

    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata("bench", root=data)
    k = 1 if mode == "single_frame" else 3
    critic = WCMRewardModel(WCMConfig(n_obs_steps=k, **CRITIC), dataset_meta=meta).eval()
    cam, state = critic.config.camera_keys[0], critic.config.state_key
    c, h, w = critic.config.input_features[cam].shape
    s_dim = critic.config.input_features[state].shape[0]
    task = meta.tasks.index[0]
    frames = {cam: torch.rand(steps + 8, n_envs, c, h, w), state: torch.randn(steps + 8, n_envs, s_dim)}
    stream = StreamingCritic(critic, num_envs=n_envs, compile=compile) if mode.startswith("streaming") else None

    @torch.inference_mode()
    def one(t: int) -> None:
        if stream is not None:
            stream.step({key: v[t] for key, v in frames.items()}, task)
        else:  # recompute from the last k frames, re-encoding all of them
            idx = torch.arange(max(t - k + 1, 0), t + 1)
            idx = torch.cat([idx[:1].repeat(k - len(idx)), idx])
            critic.compute_reward({key: v[idx].transpose(0, 1) for key, v in frames.items()} | {"task": [task] * n_envs})

    for t in range(8):
        one(t)  # warm-up (and compilation)
    start = time.perf_counter()
    for t in range(8, steps + 8):
        one(t)
    return {"s_per_step": (time.perf_counter() - start) / steps, "peak_mb": _peak_mb()}


# The paper's critic size (issue 16; the official trainer was measured against it): a 384-d,
# 4-layer, 8-head ViT over 16-px patches at 224 px per frame, a 384-d, 6-layer, 8-head trunk,
# K=3 and a frozen CLIP text encoder; batch 8, fp32. Random weights: speed does not depend on them.
PAPER = {"vision_encoder": "vit", "image_size": 224, "vit_patch_size": 16, "vit_n_layers": 4, "dim_model": 384,
         "n_layers": 6, "n_heads": 8, "dim_feedforward": 1536}  # fmt: skip
PAPER_BATCH = 8
PAPER_CHUNKS = (1, 8, 16, 32)
# Training levers, measured on a frame encoder's forward + backward alone (the part that dominates).
LEVERS = ("eager", "channels_last", "compile", "bf16")


def save_clip_text(path: Path) -> Path:
    """A CLIP text encoder of ViT-B/32's size (512-d, 12 layers; random weights) with the test suite's tokenizer."""
    import torch
    from transformers import CLIPTextConfig, CLIPTextModel

    tiny = _tiny_models()
    torch.manual_seed(0)
    config = CLIPTextConfig(vocab_size=len(tiny.WORDS) + 2, pad_token_id=0, eos_token_id=1, bos_token_id=1)
    CLIPTextModel(config).save_pretrained(path)
    tiny.save_tiny_tokenizer(path)
    return path


def _median_s(fn, steps: int, warmup: int = 3) -> float:
    """Median seconds per call: robust to the odd call slowed by another process on a shared CPU."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def inference_parts(data: str, critic_kw: dict, n_envs: int, steps: int) -> dict:
    """`compute_reward` on K frames and `StreamingCritic.step` at `n_envs`, and their parts timed alone (s).

    The parts: the observation encoder on K frames (`encode_k`) and on one (`encode_1`), the
    language conditioning on K frames and on one, the trunk over one K-window per env, the value
    head. What `compute_reward` takes beyond its parts is overhead (input checks, masks, plumbing).
    """
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
    from lerobot_wcm.critic.streaming import StreamingCritic

    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata("bench", root=data)
    critic = WCMRewardModel(WCMConfig(**{**CRITIC, **critic_kw}), dataset_meta=meta).eval()
    model, cfg = critic.model, critic.config
    k, task = cfg.n_obs_steps, meta.tasks.index[0]
    tasks = [task] * n_envs
    obs = {key: torch.rand(n_envs, k, *cfg.input_features[key].shape) for key in cfg.observation_keys}
    one = {key: v[:, -1:] for key, v in obs.items()}
    valid = torch.ones(n_envs, k, dtype=torch.bool)
    stream = StreamingCritic(critic, num_envs=n_envs)
    with torch.inference_mode():
        z = model.obs_encoder(obs, tasks)
        x = model.language(z, tasks) if model.language is not None else z
        h = model.trunk_windows(x, valid)
        timed = {
            "compute_reward": lambda: critic.compute_reward({**obs, "task": tasks}),
            "encode_k": lambda: model.obs_encoder(obs, tasks),
            "language_k": lambda: model.language(z, tasks),
            "trunk": lambda: model.trunk_windows(x, valid),
            "value_head": lambda: model.value_head.expectation(model.value_head.outputs(h)),
            "stream_step": lambda: stream.step({key: v[:, 0] for key, v in one.items()}, tasks),
            "encode_1": lambda: model.obs_encoder(one, tasks),
            "language_1": lambda: model.language(z[:, -1:], tasks),
        }
        if model.language is None:
            timed.pop("language_k"), timed.pop("language_1")
        for fn in timed.values():  # warm-up
            fn(), fn()
        times: dict[str, list[float]] = {name: [] for name in timed}
        for _ in range(steps):  # interleaved, so that a slow spell of the machine hits every part alike
            for name, fn in timed.items():
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)
        out = {name: statistics.median(t) for name, t in times.items()}
    parts = out["encode_k"] + out.get("language_k", 0.0) + out["trunk"] + out["value_head"]
    frame = out["encode_1"] + out.get("language_1", 0.0) + out["trunk"]
    return {**out, "compute_reward_vs_parts": out["compute_reward"] / parts,
            "stream_step_vs_frame_and_trunk": out["stream_step"] / frame, "peak_mb": _peak_mb()}  # fmt: skip


def stream_lever(data: str, critic_kw: dict, n_envs: int, steps: int, mode: str, device: str = "cpu") -> dict:
    """Seconds per `StreamingCritic.step` in one mode (eager, compiled, or under bf16 autocast) on `device`."""
    import contextlib

    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
    from lerobot_wcm.critic.streaming import StreamingCritic

    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata("bench", root=data)
    critic = WCMRewardModel(WCMConfig(**{**CRITIC, **critic_kw, "device": device}), dataset_meta=meta).to(device).eval()
    cfg, task = critic.config, meta.tasks.index[0]
    frame = {key: torch.rand(n_envs, *cfg.input_features[key].shape, device=device) for key in cfg.observation_keys}
    stream = StreamingCritic(critic, num_envs=n_envs, compile=mode == "compile")
    cuda, bf16 = torch.device(device).type == "cuda", mode == "bf16"
    autocast = torch.autocast(torch.device(device).type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    def step() -> None:
        stream.step(frame, task)
        if cuda:  # kernels run asynchronously: a step ends when the GPU has finished it
            torch.cuda.synchronize()

    with autocast:
        s = _median_s(step, steps, warmup=1 if bf16 and not cuda else 3)
    trainable = sum(p.numel() for p in critic.parameters() if p.requires_grad) / 1e6
    out = {"s_per_step": s, "peak_mb": _peak_mb(), "trainable_params_m": trainable}
    if cuda:
        out |= {"gpu_peak_mb": torch.cuda.max_memory_allocated() / 2**20, "gpu": torch.cuda.get_device_name()}
    return out


def encoder_lever(encoder: str, mode: str, n_frames: int, reps: int) -> dict:
    """Seconds per frame of a training step (forward + backward) of one frame encoder alone.

    `encoder`: "vit224" (the paper's) or "cnn64" (the default critic's); `mode`: one of LEVERS.
    """
    import contextlib

    import torch

    from lerobot_wcm.critic.encoders import CNNEncoder, ViTEncoder

    torch.manual_seed(0)
    if encoder == "vit224":
        net, size = ViTEncoder(3, PAPER["dim_model"], 224, PAPER["vit_patch_size"], PAPER["vit_n_layers"], PAPER["n_heads"]), 224
    else:
        from lerobot_wcm.critic.configuration_wcm import WCMConfig

        net, size = CNNEncoder(3, WCMConfig.dim_model, WCMConfig.cnn_channels), 64
    images = torch.rand(n_frames, 3, size, size)
    if mode == "channels_last":
        net, images = net.to(memory_format=torch.channels_last), images.contiguous(memory_format=torch.channels_last)
    fn = torch.compile(net) if mode == "compile" else net
    autocast = torch.autocast("cpu", dtype=torch.bfloat16) if mode == "bf16" else contextlib.nullcontext()

    def step() -> None:
        with autocast:
            out = fn(images)
        out.float().square().mean().backward()

    return {"s_per_frame": _median_s(step, reps, warmup=1 if mode == "bf16" else 2) / n_frames, "peak_mb": _peak_mb()}


VIT_SIZES = {"s16": {"hidden_size": 384, "intermediate_size": 1536, "num_attention_heads": 6},  # DINOv2-small's class
             "b16": {}}  # ViTConfig's defaults are ViT-B/16's: 768-d, 12 layers, 12 heads


def save_vit(path: Path, size: str = "s16") -> Path:
    """A 12-layer ViT over 16-px patches at 224 px (`VIT_SIZES`) with random weights, saved for from_pretrained."""
    import torch
    from transformers import ViTConfig, ViTModel

    torch.manual_seed(0)
    ViTModel(ViTConfig(image_size=224, patch_size=16, num_hidden_layers=12, **VIT_SIZES[size])).save_pretrained(path)
    return path


def make_cache(data: str, tower: str, out: Path) -> dict:
    """Run `cache-latents`; return its wall time (a one-off cost, amortised over training)."""
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.latents import CacheLatentsConfig, cache_latents

    start = time.perf_counter()
    cache_latents(CacheLatentsConfig(DatasetSource("bench", data), out, tower, batch_size=32))
    return {"s": time.perf_counter() - start, "peak_mb": _peak_mb()}


def _small_pi():
    """The test suite's π0 / π0.5 shrinker (tests/tiny_models.py) at its `SMALL` size: LeRobot
    hard-codes the real sizes, so each process that builds or loads one patches them first."""
    tiny_models = _tiny_models()
    tiny_models.patch_tiny_pi(tiny_models.SMALL_GEMMA, tiny_models.SMALL_SIGLIP)
    return tiny_models


def _tiny_models():
    """The test suite's local Hugging Face model builders (tests/tiny_models.py)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import tiny_models

    return tiny_models


def make_small_vla(root: Path) -> str:
    """A small π0.5 checkpoint with its processors (224 px, 4-layer 192-d SigLIP, 4-layer 256-d Gemma)."""
    tiny = _small_pi()
    tokenizer = tiny.save_tiny_bpe_tokenizer(root / "tokenizer")
    return str(tiny.save_tiny_pi_vla(root / "vla", "pi05", tokenizer, image_resolution=[224, 224]))


def make_vla_cache(data: str, vla: str, out: Path) -> dict:
    """`cache-latents --vla_path`: the VLA prefix over every frame once; its wall time."""
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.latents import CacheLatentsConfig, cache_latents

    _small_pi()
    start = time.perf_counter()
    cache_latents(CacheLatentsConfig(DatasetSource("bench", data), out, vla_path=vla, batch_size=32))
    return {"s": time.perf_counter() - start, "peak_mb": _peak_mb()}


def vla_train_rate(data: str, vla: str, steps: int) -> dict:
    _small_pi()
    return train_rate(data, 8, steps, 8, {"vision_encoder": "vla_prefix", "vla_path": vla})


def isolated(fn, *args) -> dict:
    """Run one measurement in a fresh process, so that its peak memory is its own."""
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


# Measured unless --only names others; "gpu" (below) must be named.
CPU_SECTIONS = ("chunked", "frozen", "vla", "latency", "paper", "loader")
SECTIONS = (*CPU_SECTIONS, "gpu")
# The full-size critic, for a GPU: a trained ViT-B/16 tower per frame (through
# `vision_encoder=hf`, projected to the trunk's width) and the paper's trunk, K=3, the CLIP text
# encoder: about 100M trainable parameters. The paper's robot is controlled at 10 Hz.
FULL = {**PAPER, "vision_encoder": "hf"}
FULL_BATCHES = (1, 64)
CONTROL_HZ = 10


def measure_gpu(tmp: Path, quick: bool, device: str) -> dict[str, dict]:
    """The full-size critic's streaming step on an accelerator, fp32 and bf16, at batch 1 and 64."""
    import torch

    if torch.device(device).type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--only gpu needs a CUDA GPU and none is visible; --device=cpu runs the same section on the CPU")
    kw = {**FULL, "text_encoder": str(save_clip_text(tmp / "clip_text")), "vision_pretrained_name": str(save_vit(tmp / "vit_b16", "b16"))}
    data = str(make_data(tmp / "full", episodes_per_kind=1, image_size=224))  # only its metadata is read
    raw: dict[str, dict] = {}
    for n_envs in FULL_BATCHES[:1] if quick else FULL_BATCHES:
        for mode in ("eager", "bf16"):
            print(f"Full-size streaming step on {device}, {mode}, batch {n_envs} ...", flush=True)
            raw[f"full_stream_{mode}_b{n_envs}"] = isolated(stream_lever, data, kw, n_envs, 3 if quick else 50, mode, device)
    return raw


def report_gpu(raw: dict, device: str) -> dict[str, float]:
    """Print the full-size streaming step per batch and precision against the 10 Hz control period."""
    ratios: dict[str, float] = {}
    first = next(r for name, r in raw.items() if name.startswith("full_stream_"))
    print(f"\nFull-size critic (a ViT-B/16 tower per 224-px frame, the paper's 384-d 6-layer trunk, K=3, CLIP text; "
          f"{first['trainable_params_m']:.0f} M trainable parameters) on {first.get('gpu', device)}, "
          f"streaming step (one new frame per env), goal: within the {1e3 / CONTROL_HZ:.0f} ms of a {CONTROL_HZ} Hz step")
    for name, r in raw.items():
        if name.startswith("full_stream_"):
            mem = f"  GPU peak {r['gpu_peak_mb']:.0f} MB" if "gpu_peak_mb" in r else ""
            print(f"  {name:<24} {1e3 * r['s_per_step']:8.2f} ms{mem}  ({r['s_per_step'] * CONTROL_HZ:.2f} of a control period)")
            ratios[f"{name}_of_control_period"] = r["s_per_step"] * CONTROL_HZ
    return ratios


def measure_paper(tmp: Path, quick: bool, passes: int) -> dict[str, dict]:
    """The paper-size critic: training per chunk size, inference against its parts, the levers."""
    clip = str(save_clip_text(tmp / "clip_text"))
    kw = {**PAPER, "text_encoder": clip}
    print("Generating and labelling the paper-size dataset (224 px toy task) ...", flush=True)
    data = str(make_data(tmp / "paper", episodes_per_kind=1 if quick else 2, image_size=224))
    raw: dict[str, dict] = {}
    budget = 12 if quick else 36  # frames per measurement ~ steps * (L + K): about 30 s each at full size
    runs = {f"paper_train_L{chunk}": (train_rate, data, chunk, max(1, round(budget / (chunk + 3))), PAPER_BATCH, kw)
            for chunk in (PAPER_CHUNKS[:2] if quick else PAPER_CHUNKS)}  # fmt: skip
    runs["paper_train_L8_workers2"] = (train_rate, data, 8, max(1, round(budget / 11)), PAPER_BATCH, kw, 2)
    for encoder, n_frames in (("vit224", 16), ("cnn64", 256)):
        for mode in LEVERS[:3]:  # bf16 (seconds per frame without bf16 instructions) runs once, below
            runs[f"lever_{encoder}_{mode}"] = (encoder_lever, encoder, mode, n_frames, 1 if quick else 3)
    # Passes over every configuration in turn, the best of each kept: a slow spell of the shared
    # machine then costs a pass, not a configuration (each pass's figure is kept too).
    for i in range(passes):
        for name, (fn, *args) in runs.items():
            print(f"Pass {i + 1}/{passes}: {name} ...", flush=True)
            r = isolated(fn, *args)
            rate = r["windows_per_s"] if "windows_per_s" in r else 1 / r["s_per_frame"]
            seen = raw[name]["pass_rates"] if name in raw else []
            if not seen or rate > max(seen):
                raw[name] = r
            raw[name]["pass_rates"] = [*seen, rate]  # windows/s, or frames/s for a lever
    for encoder in ("vit224", "cnn64"):
        print(f"Encoder lever: {encoder}, bf16 ...", flush=True)
        raw[f"lever_{encoder}_bf16"] = isolated(encoder_lever, encoder, "bf16", 2 if encoder == "vit224" else 32, 1)
    for n_envs, steps in ((1, 5 if quick else 20), (16, 2 if quick else 5)):
        print(f"Paper-size inference and its parts, batch {n_envs} ...", flush=True)
        raw[f"paper_inference_b{n_envs}"] = isolated(inference_parts, data, kw, n_envs, steps)
        for mode in ("compile", "bf16"):
            print(f"Paper-size streaming step, {mode}, batch {n_envs} ...", flush=True)
            raw[f"paper_stream_{mode}_b{n_envs}"] = isolated(stream_lever, data, kw, n_envs, 2 if mode == "bf16" else steps, mode)
    return raw


def report_paper(raw: dict, profile: bool) -> dict[str, float]:
    """Print the paper-size tables (and, with `profile`, where a step's time goes); return the headline ratios."""
    from lerobot_wcm.critic.configuration_wcm import WCMConfig

    ratios: dict[str, float] = {}
    base = raw["paper_train_L1"]

    def per_target(r: dict) -> float:
        return r["peak_mb"] / r["windows_per_step"]

    print(f"\nPaper-size critic ({PAPER}, K=3, CLIP text encoder, batch {PAPER_BATCH}, fp32), data loading included")
    trained = sorted((name for name in raw if name.startswith("paper_train_L")), key=lambda n: (len(n), n))
    for name in trained:
        r = raw[name]
        speed, memory = r["windows_per_s"] / base["windows_per_s"], per_target(r) / per_target(base)
        # Frames encoded per target: K + 1 per window, (L + K) / L in a chunk of L targets; the
        # encoder's forward and backward are nearly all of a step, so this ratio bounds the gain.
        chunk, k = int(name.split("_L")[1].split("_")[0]), WCMConfig.n_obs_steps
        print(f"  {name:<24} {r['windows_per_s']:6.2f} targets/s  {r['s_per_step']:6.2f} s/step  peak {r['peak_mb']:5.0f} MB"
              f"  {per_target(r):5.1f} MB/target   {speed:4.2f}x speed (frame bound {(k + 1) * chunk / (chunk + k):.2f}x)"
              f"  {memory:4.2f}x memory per target")
    best = max((n for n in trained if "workers" not in n), key=lambda n: raw[n]["windows_per_s"])
    ratios["paper_train_best_vs_per_window"] = raw[best]["windows_per_s"] / base["windows_per_s"]
    ratios["paper_memory_per_target_vs_per_window"] = per_target(raw[best]) / per_target(base)
    print(f"  best ({best}) / per-window: {ratios['paper_train_best_vs_per_window']:.2f}x (goal >= 10x), memory per "
          f"target {ratios['paper_memory_per_target_vs_per_window']:.2f}x (goal <= 0.5x)")
    for n_envs in (1, 16):
        r = raw[f"paper_inference_b{n_envs}"]
        parts = "  ".join(f"{name} {1e3 * r[name]:.1f}" for name in ("encode_k", "language_k", "trunk", "value_head") if name in r)
        print(f"  batch {n_envs:>2}: compute_reward {1e3 * r['compute_reward']:.1f} ms = {r['compute_reward_vs_parts']:.2f}x its "
              f"parts ({parts} ms; goal <= 1.1x)")
        print(f"            stream step {1e3 * r['stream_step']:.1f} ms = {r['stream_step_vs_frame_and_trunk']:.2f}x one frame's "
              f"encode {1e3 * (r['encode_1'] + r.get('language_1', 0.0)):.1f} + trunk {1e3 * r['trunk']:.1f} ms (goal <= 1.2x); "
              f"compiled {1e3 * raw[f'paper_stream_compile_b{n_envs}']['s_per_step']:.1f} ms, "
              f"bf16 autocast {1e3 * raw[f'paper_stream_bf16_b{n_envs}']['s_per_step']:.1f} ms")
        ratios[f"paper_compute_reward_vs_parts_b{n_envs}"] = r["compute_reward_vs_parts"]
        ratios[f"paper_stream_vs_frame_and_trunk_b{n_envs}"] = r["stream_step_vs_frame_and_trunk"]
    for encoder in ("vit224", "cnn64"):
        eager = raw[f"lever_{encoder}_eager"]["s_per_frame"]
        cells = "  ".join(f"{mode} {eager / raw[f'lever_{encoder}_{mode}']['s_per_frame']:.2f}x" for mode in LEVERS[1:])
        print(f"  {encoder} encoder, forward + backward: eager {1e3 * eager:.2f} ms/frame; speed-up of {cells}")
    if profile:
        for name in ("paper_train_L1", best):
            phases = raw[name]["phases"]
            total = sum(phases.values())
            print(f"\n  Where one training step goes, {name} ({total:.2f} s):")
            for phase, s in sorted(phases.items(), key=lambda kv: -kv[1]):
                print(f"    {phase:<14} {s:8.3f} s  {100 * s / total:5.1f}%")
        r = raw["paper_inference_b1"]
        print(f"\n  Where one compute_reward at batch 1 goes ({1e3 * r['compute_reward']:.1f} ms):")
        parts = {name: r[name] for name in ("encode_k", "language_k", "trunk", "value_head") if name in r}
        parts["overhead"] = r["compute_reward"] - sum(parts.values())
        for phase, s in parts.items():
            print(f"    {phase:<14} {1e3 * s:8.2f} ms  {100 * s / r['compute_reward']:5.1f}%")
    return ratios


def report(raw: dict, modes: list[str]) -> dict:
    """Print each measured section's table and return its headline ratios."""
    ratios: dict[str, float] = {}

    def rows(names: tuple[str, ...], fmt: str) -> None:
        for name in names:
            r = raw[name]
            print(f"  {name:<20} {r['windows_per_s']:{fmt}} windows/s  {r['s_per_step']:.3f} s/step  peak {r['peak_mb']:.0f} MB")

    if "train_chunked" in raw:
        ratios["train_chunked_vs_naive"] = raw["train_chunked"]["windows_per_s"] / raw["train_naive"]["windows_per_s"]
        print("\nTraining (K=3, batch 32 samples, data loading included)")
        rows(("train_naive", "train_chunked"), "8.0f")
        print(f"  chunked / naive: {ratios['train_chunked_vs_naive']:.2f}x   (goal >= 3x)")
    if "train_frozen_cached" in raw:
        ratios["train_cached_vs_images"] = raw["train_frozen_cached"]["windows_per_s"] / raw["train_frozen_images"]["windows_per_s"]
        print("\nTraining with a frozen ViT-S/16 (224 px), chunked, batch 8 samples")
        rows(("train_frozen_images", "train_frozen_cached"), "8.1f")
        print(f"  cached latents / images: {ratios['train_cached_vs_images']:.1f}x   (goal >= 10x); "
              f"cache-latents itself took {raw['cache_latents']['s']:.0f} s once")
    if "train_vla_cached" in raw:
        ratios["train_vla_cached_vs_images"] = raw["train_vla_cached"]["windows_per_s"] / raw["train_vla_images"]["windows_per_s"]
        print("\nTraining on a small π0.5 VLA prefix (frozen; 224 px, 4-layer 192-d SigLIP, 4-layer 256-d Gemma), "
              "chunked, batch 8 samples")
        rows(("train_vla_images", "train_vla_cached"), "8.1f")
        print(f"  cached prefix / live prefix: {ratios['train_vla_cached_vs_images']:.1f}x   (goal >= 10x); "
              f"cache-latents --vla_path took {raw['cache_vla_prefix']['s']:.0f} s once")
    if "latency_streaming_b1" in raw:
        ratios["stream_latency_vs_single_frame"] = raw["latency_streaming_b1"]["s_per_step"] / raw["latency_single_frame_b1"]["s_per_step"]
        print("\nPer-step critic latency")
        for n_envs in (1, 16):
            for mode in modes:
                r = raw[f"latency_{mode}_b{n_envs}"]
                print(f"  {mode:<19} batch {n_envs:>2}: {1e3 * r['s_per_step']:7.2f} ms  peak {r['peak_mb']:.0f} MB")
        for n_envs in (1, 16):
            ratio = raw[f"latency_streaming_b{n_envs}"]["s_per_step"] / raw[f"latency_single_frame_b{n_envs}"]["s_per_step"]
            naive = raw[f"latency_naive_b{n_envs}"]["s_per_step"] / raw[f"latency_streaming_b{n_envs}"]["s_per_step"]
            print(f"  batch {n_envs:>2}: streaming / single-frame {ratio:.2f}x (goal <= 1.3x); naive / streaming {naive:.2f}x")
    if "loader" in raw:
        r = raw["loader"]
        ratios["loader_direct_vs_stock"] = r["direct_samples_per_s"] / r["stock_samples_per_s"]
        print(f"\nLeRobotDataset samples/s, state-only buffer ({r['frames']} frames), action chunk 10 + K=3 frames, "
              f"median of {len(r['per_rep']['stock'])} alternated passes over {r['samples']} samples")
        print(f"  LeRobot 0.6.1 window query {r['stock_samples_per_s']:8.0f}   read_windows_directly {r['direct_samples_per_s']:8.0f}   "
              f"{ratios['loader_direct_vs_stock']:.2f}x   same tensors: {r['same_tensors']}")
    return ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer steps (finishes within 5 minutes)")
    parser.add_argument("--json", type=Path, help="write the headline ratios and raw figures here")
    parser.add_argument("--compile", action="store_true", help="also measure torch.compile for the streaming critic")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=list(CPU_SECTIONS),
                        help="measure only these sections (gpu: the full-size critic on --device, only when named)")
    parser.add_argument("--device", default="cuda", help="gpu section: where the full-size critic runs")
    parser.add_argument("--passes", type=int, default=2, help="paper section: passes over its training configurations (best kept)")
    parser.add_argument("--profile", action="store_true", help="print where the time of a paper-size training and inference step goes")
    args = parser.parse_args()
    train_steps, latency_steps = (15, 30) if args.quick else (60, 200)
    cached_steps = (2, 30) if args.quick else (6, 100)  # image steps through the tower take seconds
    modes = ["streaming", "naive", "single_frame"] + (["streaming_compiled"] if args.compile else [])

    with tempfile.TemporaryDirectory() as tmp:
        if {"chunked", "latency"} & set(args.only):
            print("Generating and labelling the benchmark dataset (64 px toy task) ...", flush=True)
            data = str(make_data(Path(tmp), episodes_per_kind=6 if args.quick else 12, image_size=64))
        if {"frozen", "vla"} & set(args.only):
            # A smaller dataset of the same kind for the frozen encoders: caching runs the encoder
            # over every frame once, and the training rate does not depend on the dataset's size.
            small = str(make_data(Path(tmp) / "small", episodes_per_kind=1 if args.quick else 2, image_size=64))
        raw: dict[str, dict] = {}
        if "chunked" in args.only:
            for name, chunk in (("train_naive", 1), ("train_chunked", 8)):
                print(f"Training rate: {name} ...", flush=True)
                raw[name] = isolated(train_rate, data, chunk, train_steps, 32)
        if "frozen" in args.only:
            tower = str(save_vit(Path(tmp) / "vit_s16"))
            frozen = {"vision_encoder": "hf", "vision_pretrained_name": tower, "freeze_vision_encoder": True}
            print("Caching latents with the frozen ViT-S/16 ...", flush=True)
            raw["cache_latents"] = isolated(make_cache, small, tower, Path(tmp) / "latents")
            for name, root, steps in (("train_frozen_images", small, cached_steps[0]), ("train_frozen_cached", str(Path(tmp) / "latents"), cached_steps[1])):
                print(f"Training rate: {name} ...", flush=True)
                raw[name] = isolated(train_rate, root, 8, steps, 8, frozen)
        if "vla" in args.only:
            print("Small π0.5 VLA prefix: caching, then training on images vs on the cache ...", flush=True)
            vla = isolated(make_small_vla, Path(tmp))
            raw["cache_vla_prefix"] = isolated(make_vla_cache, small, vla, Path(tmp) / "vla_latents")
            for name, root, steps in (("train_vla_images", small, cached_steps[0] * 2), ("train_vla_cached", str(Path(tmp) / "vla_latents"), cached_steps[1])):
                print(f"Training rate: {name} ...", flush=True)
                raw[name] = isolated(vla_train_rate, root, vla, steps)
        if "latency" in args.only:
            for n_envs in (1, 16):
                for mode in modes:
                    print(f"Latency: {mode}, {n_envs} env(s) ...", flush=True)
                    raw[f"latency_{mode}_b{n_envs}"] = isolated(latency, data, mode, n_envs, latency_steps, mode.endswith("compiled"))
        if "paper" in args.only:
            raw |= measure_paper(Path(tmp), args.quick, args.passes)
        if "loader" in args.only:
            print("State-only MetaWorld buffer: LeRobot's window query vs read_windows_directly ...", flush=True)
            buffer = str(isolated(make_state_buffer, Path(tmp) / "state", 1 if args.quick else 3))
            raw["loader"] = isolated(loader_rate, buffer, 200 if args.quick else 1000, 3 if args.quick else 5)
        if "gpu" in args.only:
            raw |= measure_gpu(Path(tmp), args.quick, args.device)

    ratios = report(raw, modes)
    if "paper" in args.only:
        ratios |= report_paper(raw, args.profile)
    if "gpu" in args.only:
        ratios |= report_gpu(raw, args.device)
    if args.json:
        from lerobot_wcm.experiment import write_json_atomic

        write_json_atomic(args.json, {**ratios, "raw": raw})
        print(f"\nWritten to {args.json}")


if __name__ == "__main__":
    main()
