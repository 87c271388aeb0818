"""Speed of WCM training and inference, measured side by side in one run on this machine.

    python benchmarks/speed.py [--quick] [--json PATH] [--compile] [--only chunked frozen vla latency]

1. Training windows per second, data loading included. A training window is K frames of
   history with a value target and a next-latent target (K+1 frames). Chunked samples
   (chunk_size=8: each frame of the chunk decoded and encoded once) vs naive per-window samples
   (chunk_size=1: K+1 frames decoded and encoded for each window), K=3, on a generated dataset.
2. Per-step critic latency for control loops: the streaming critic (encodes one new frame per
   env) vs naive re-encoding of K frames vs a single-frame critic, at batch 1 and 16.
3. Peak memory (max RSS) of each measurement; every measurement runs in its own fresh process.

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
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

CRITIC = dict(text_encoder=None, device="cpu")


def make_data(root: Path, episodes_per_kind: int, image_size: int) -> Path:
    from lerobot_wcm.data.datagen.toy import ToyGenConfig, generate
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    raw = generate(ToyGenConfig(output_dir=root / "raw", episodes_per_kind=episodes_per_kind, image_size=image_size))
    return label_returns(LabelReturnsConfig(dataset=DatasetSource("bench/toy", str(raw)), output_dir=root / "labelled"))


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def train_rate(data: str, chunk_size: int, steps: int, batch_size: int, critic_kw: dict | None = None) -> dict:
    """Training windows per second, through LeRobotDataset + DataLoader as lerobot-train does."""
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
    cfg = WCMConfig(chunk_size=chunk_size, **CRITIC, **(critic_kw or {}))
    critic = WCMRewardModel(cfg, dataset_meta=meta).train()
    pre, _ = make_wcm_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = LeRobotDataset("bench", root=data, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    def batches():  # endless, like lerobot-train's cycling loader
        while True:
            yield from torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, drop_last=True)

    loader = batches()
    opt = torch.optim.AdamW(critic.get_optim_params(), lr=1e-4)
    k = cfg.n_obs_steps

    def one_step() -> int:
        batch = pre(next(loader))
        loss, _ = critic.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        # Windows with both targets: the last frame and its successor exist.
        valid = ~batch[f"{cfg.state_key}_is_pad"]
        return int((valid[:, k - 1 : -1] & valid[:, k:]).sum())

    one_step()  # warm-up
    start, windows = time.perf_counter(), 0
    for _ in range(steps):
        windows += one_step()
    elapsed = time.perf_counter() - start
    return {"windows_per_s": windows / elapsed, "s_per_step": elapsed / steps, "peak_mb": _peak_mb()}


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


def save_vit_s16(path: Path) -> Path:
    """ViT-S/16 at 224 px (DINOv2-small's size class) with random weights, saved for from_pretrained."""
    import torch
    from transformers import ViTConfig, ViTModel

    torch.manual_seed(0)
    config = ViTConfig(image_size=224, patch_size=16, hidden_size=384, intermediate_size=1536,
                       num_hidden_layers=12, num_attention_heads=6)
    ViTModel(config).save_pretrained(path)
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
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import tiny_models

    tiny_models.patch_tiny_pi(tiny_models.SMALL_GEMMA, tiny_models.SMALL_SIGLIP)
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
    return train_rate(data, 8, steps, 8, dict(vision_encoder="vla_prefix", vla_path=vla))


def isolated(fn, *args) -> dict:
    """Run one measurement in a fresh process, so that its peak memory is its own."""
    with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


SECTIONS = ("chunked", "frozen", "vla", "latency")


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
    return ratios


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer steps (finishes within 5 minutes)")
    parser.add_argument("--json", type=Path, help="write the headline ratios and raw figures here")
    parser.add_argument("--compile", action="store_true", help="also measure torch.compile for the streaming critic")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="measure only these sections")
    args = parser.parse_args()
    train_steps, latency_steps = (15, 30) if args.quick else (60, 200)
    cached_steps = (2, 30) if args.quick else (6, 100)  # image steps through the tower take seconds
    modes = ["streaming", "naive", "single_frame"] + (["streaming_compiled"] if args.compile else [])

    with tempfile.TemporaryDirectory() as tmp:
        print("Generating and labelling the benchmark dataset (64 px toy task) ...", flush=True)
        data = str(make_data(Path(tmp), episodes_per_kind=6 if args.quick else 12, image_size=64))
        # A smaller dataset of the same kind for the frozen encoders: caching runs the encoder
        # over every frame once, and the training rate does not depend on the dataset's size.
        small = str(make_data(Path(tmp) / "small", episodes_per_kind=1 if args.quick else 2, image_size=64))
        raw: dict[str, dict] = {}
        if "chunked" in args.only:
            for name, chunk in (("train_naive", 1), ("train_chunked", 8)):
                print(f"Training rate: {name} ...", flush=True)
                raw[name] = isolated(train_rate, data, chunk, train_steps, 32)
        if "frozen" in args.only:
            tower = str(save_vit_s16(Path(tmp) / "vit_s16"))
            frozen = dict(vision_encoder="hf", vision_pretrained_name=tower, freeze_vision_encoder=True)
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

    ratios = report(raw, modes)
    if args.json:
        from lerobot_wcm.experiment import write_json_atomic

        write_json_atomic(args.json, {**ratios, "raw": raw})
        print(f"\nWritten to {args.json}")


if __name__ == "__main__":
    main()
