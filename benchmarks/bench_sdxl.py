"""Time and peak memory of one SDXL SDS step: approximate encoder vs the real VAE encoder.

Setting (paper, docs/method.md §4 and §9): 4 views per step, classifier-free guidance (so one UNet call on a
batch of 8 latents 4×128×128), UNet and text encoders in fp16, the VAE in fp32 (its config says
``force_upcast``, as diffusers assumes). One step = encode the renders, add noise, CFG noise
prediction, SDS loss, backward to the renders (B, 3, 128, 128):

- ``approx``: the fitted 4×4 linear map on the 128² render (the paper's choice);
- ``vae``: the real VAE encoder on the render upsampled to 1024² (the ablation; gradients flow
  through the whole encoder at 1024²);
- ``vae+ckpt``: the same with gradient checkpointing in the VAE encoder;
- ``unet``: the CFG UNet call alone (no encoder, no backward), for reference.

The models are built from SDXL base 1.0's published configs (written below; nothing is
downloaded) with random weights: speed and memory do not depend on the weight values. The text
encoders use the kit's tiny tokenizer vocabulary (ids < 600), which does not change the cost.

    python benchmarks/bench_sdxl.py                 # CUDA, full-size SDXL (needs ~40+ GB for "vae")
    python benchmarks/bench_sdxl.py --tiny          # CPU smoke test with the tiny SDXL-shaped model
    python benchmarks/bench_sdxl.py --modes approx unet --repeats 10

Prints a table and writes benchmarks/results/bench_sdxl.json (bench_sdxl_tiny.json for --tiny).
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).resolve().parent / "results"

#: stabilityai/stable-diffusion-xl-base-1.0, unet/config.json
SDXL_UNET_CONFIG = dict(
    sample_size=128,
    in_channels=4,
    out_channels=4,
    center_input_sample=False,
    flip_sin_to_cos=True,
    freq_shift=0,
    down_block_types=("DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"),
    mid_block_type="UNetMidBlock2DCrossAttn",
    up_block_types=("CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"),
    only_cross_attention=False,
    block_out_channels=(320, 640, 1280),
    layers_per_block=2,
    downsample_padding=1,
    mid_block_scale_factor=1,
    act_fn="silu",
    norm_num_groups=32,
    norm_eps=1e-5,
    cross_attention_dim=2048,
    transformer_layers_per_block=(1, 2, 10),
    attention_head_dim=(5, 10, 20),
    num_attention_heads=None,
    dual_cross_attention=False,
    use_linear_projection=True,
    class_embed_type=None,
    addition_embed_type="text_time",
    addition_time_embed_dim=256,
    num_class_embeds=None,
    upcast_attention=False,
    resnet_time_scale_shift="default",
    resnet_skip_time_act=False,
    resnet_out_scale_factor=1.0,
    time_embedding_type="positional",
    conv_in_kernel=3,
    conv_out_kernel=3,
    projection_class_embeddings_input_dim=2816,  # 1280 (pooled text) + 6 * 256 (time ids)
    addition_embed_type_num_heads=64,
)

#: stabilityai/stable-diffusion-xl-base-1.0, vae/config.json
SDXL_VAE_CONFIG = dict(
    in_channels=3,
    out_channels=3,
    down_block_types=("DownEncoderBlock2D",) * 4,
    up_block_types=("UpDecoderBlock2D",) * 4,
    block_out_channels=(128, 256, 512, 512),
    layers_per_block=2,
    act_fn="silu",
    latent_channels=4,
    norm_num_groups=32,
    sample_size=1024,
    scaling_factor=0.13025,
    force_upcast=True,
)

#: text_encoder (CLIP ViT-L/14) and text_encoder_2 (OpenCLIP ViT-bigG/14) of SDXL base 1.0
SDXL_TEXT_CONFIGS = (
    dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
         projection_dim=768, hidden_act="quick_gelu"),
    dict(hidden_size=1280, intermediate_size=5120, num_hidden_layers=32, num_attention_heads=20,
         projection_dim=1280, hidden_act="gelu"),
)  # fmt: skip

#: stabilityai/stable-diffusion-xl-base-1.0, scheduler/scheduler_config.json (as a DDPM schedule)
SDXL_SCHEDULER_CONFIG = dict(
    num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
    prediction_type="epsilon", clip_sample=False, steps_offset=1, timestep_spacing="leading",
)  # fmt: skip


def build_components(
    tiny: bool, device: torch.device, dtype: torch.dtype, vae_dtype: torch.dtype, folder: Path
):
    """SDXLComponents with random weights: full-size SDXL configs, or the tiny ones."""
    from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTextModelWithProjection, CLIPTokenizer

    from geostyle_lab.guidance.sdxl_models import SDXLComponents
    from geostyle_lab.guidance.tiny import tiny_sdxl_configs, write_clip_vocabulary

    vocab = write_clip_vocabulary(folder / "tokenizer")
    tokenizer = CLIPTokenizer.from_pretrained(folder / "tokenizer")
    special = dict(
        bos_token_id=vocab - 2, eos_token_id=vocab - 1, pad_token_id=vocab - 1, max_position_embeddings=77
    )
    if tiny:
        configs = tiny_sdxl_configs(vocab)
        unet_cfg, vae_cfg = configs["unet"], configs["vae"]
        text_cfgs = (configs["text_encoder"], configs["text_encoder_2"])
        sched_cfg = configs["scheduler"]
    else:
        unet_cfg, vae_cfg, sched_cfg = SDXL_UNET_CONFIG, SDXL_VAE_CONFIG, SDXL_SCHEDULER_CONFIG
        text_cfgs = tuple({**c, **special, "vocab_size": 49408} for c in SDXL_TEXT_CONFIGS)
    torch.manual_seed(0)
    with torch.device(device):  # initialize on the device: fast, and no 10 GB fp32 copy in host memory
        unet = _cast(UNet2DConditionModel(**unet_cfg), dtype)
        vae = _cast(AutoencoderKL(**vae_cfg), vae_dtype)
        text_encoder = _cast(CLIPTextModel(CLIPTextConfig(**text_cfgs[0])), dtype)
        text_encoder_2 = _cast(CLIPTextModelWithProjection(CLIPTextConfig(**text_cfgs[1])), dtype)
    for module in (unet, vae, text_encoder, text_encoder_2):
        module.eval().requires_grad_(False)
    return SDXLComponents(
        unet=unet,
        vae=vae,
        text_encoder=text_encoder,
        text_encoder_2=text_encoder_2,
        tokenizer=tokenizer,
        tokenizer_2=tokenizer,
        scheduler=DDPMScheduler(**sched_cfg),
        folder=folder,
        config_hash="bench-random-weights",
    )


def _cast(module: torch.nn.Module, dtype: torch.dtype) -> torch.nn.Module:
    return module if next(module.parameters()).dtype == dtype else module.to(dtype)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _gib(n: int) -> float:
    return n / 2**30


def bench_mode(
    components, mode: str, views: int, render: int, latent: int, vae_res: int, repeats: int, device
):
    from geostyle_lab.guidance.encoder import LinearEncoder
    from geostyle_lab.guidance.sdxl import SDXLGuidance

    g = torch.Generator(device=device).manual_seed(0)
    if mode == "approx":
        encoder = LinearEncoder(torch.randn(4, 4, generator=torch.Generator().manual_seed(0)))
    else:
        encoder = "vae"
    if mode == "vae+ckpt":
        components.vae.enable_gradient_checkpointing()
    else:
        components.vae.disable_gradient_checkpointing()
    guidance = SDXLGuidance(components, encoder=encoder, latent_size=latent, vae_resolution=vae_res)
    images = torch.rand(views, 3, render, render, device=device, generator=g).requires_grad_(True)
    guidance.text_embeddings()  # cached once, as in a run

    if mode == "unet":
        z_t = torch.randn(views, 4, latent, latent, device=device, generator=g)
        t = torch.full((views,), 500, device=device, dtype=torch.long)

        def step():
            guidance.predict_noise(z_t, t)
    else:

        def step():
            images.grad = None
            out = guidance(images, generator=g)
            out["sds"].backward()

    for _ in range(2):  # warm-up (cuDNN autotuning, allocator)
        step()
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    start = time.perf_counter()
    for _ in range(repeats):
        step()
    _sync(device)
    elapsed = (time.perf_counter() - start) / repeats
    row = {
        "mode": mode,
        "views": views,
        "unet_batch": 2 * views,
        "render": render,
        "latent": latent,
        "vae_resolution": vae_res if mode.startswith("vae") else None,
        "ms_per_step": 1000 * elapsed,
        "steps_per_s": 1 / elapsed,
    }
    if device.type == "cuda":
        row["peak_gib"] = _gib(torch.cuda.max_memory_allocated(device))
        row["step_extra_gib"] = _gib(torch.cuda.max_memory_allocated(device) - base)
    if mode != "unet":
        row["grad_finite"] = bool(torch.isfinite(images.grad).all())
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiny", action="store_true", help="tiny SDXL-shaped model on the CPU (smoke test)")
    parser.add_argument("--modes", nargs="+", default=["unet", "approx", "vae", "vae+ckpt"],
                        choices=["unet", "approx", "vae", "vae+ckpt"])  # fmt: skip
    parser.add_argument("--views", type=int, default=4, help="views per SDS step (paper: 4)")
    parser.add_argument("--repeats", type=int, default=None, help="timed steps per mode (default 5; tiny 2)")
    parser.add_argument("--device", default=None, help="default: cuda (cpu with --tiny)")
    parser.add_argument("--vae-fp16", action="store_true", help="run the VAE in fp16 instead of fp32")
    parser.add_argument("--out", type=Path, default=None, help="JSON output path")
    args = parser.parse_args(argv)

    device = torch.device(args.device or ("cpu" if args.tiny else "cuda"))
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("CUDA is not available: use --tiny for the CPU smoke test")
    dtype = torch.float16 if device.type == "cuda" else torch.float32
    vae_dtype = torch.float16 if (args.vae_fp16 and device.type == "cuda") else torch.float32
    repeats = args.repeats or (2 if args.tiny else 5)
    render, latent, vae_res = (16, 8, 64) if args.tiny else (128, 128, 1024)
    out_path = args.out or RESULTS / ("bench_sdxl_tiny.json" if args.tiny else "bench_sdxl.json")

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        components = build_components(args.tiny, device, dtype, vae_dtype, Path(tmp))
        _sync(device)
        build_s = time.perf_counter() - start
        weights_gib = _gib(torch.cuda.memory_allocated(device)) if device.type == "cuda" else None
        n_unet = sum(p.numel() for p in components.unet.parameters())
        rows = []
        for mode in args.modes:
            try:
                rows.append(
                    bench_mode(components, mode, args.views, render, latent, vae_res, repeats, device)
                )
            except torch.cuda.OutOfMemoryError as exc:
                rows.append({"mode": mode, "views": args.views, "error": f"out of memory: {str(exc)[:120]}"})
            if device.type == "cuda":
                gc.collect()
                torch.cuda.empty_cache()

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    kind = "tiny" if args.tiny else "full-size"
    precision = f"UNet {str(dtype).removeprefix('torch.')}, VAE {str(vae_dtype).removeprefix('torch.')}"
    print(f"SDXL SDS step ({kind} random-weight model, UNet {n_unet / 1e6:.1f}M params), {args.views} views, "
          f"{precision}, on {name}")  # fmt: skip
    columns = (("mode", 9), ("unet batch", 10), ("render", 7), ("vae in", 7), ("ms/step", 9), ("steps/s", 8),
               ("peak GiB", 9))  # fmt: skip
    header = " ".join(f"{name:>{width}}" for name, width in columns)
    print(header)
    print("-" * len(header))
    for r in rows:
        if "error" in r:
            print(f"{r['mode']:>9}  {r['error']}")
            continue
        peak = f"{r['peak_gib']:>9.2f}" if "peak_gib" in r else f"{'-':>9}"
        vae_in = f"{r['vae_resolution']}²" if r["vae_resolution"] else "-"
        print(f"{r['mode']:>9} {r['unet_batch']:>10} {str(r['render']) + '²':>7} {vae_in:>7} "
              f"{r['ms_per_step']:>9.1f} {r['steps_per_s']:>8.2f} {peak}")  # fmt: skip
    meta = {
        "tiny": args.tiny,
        "device": name,
        "dtype": str(dtype),
        "vae_dtype": str(vae_dtype),
        "unet_params": n_unet,
        "weights_gib": weights_gib,
        "build_s": build_s,
        "repeats": repeats,
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
