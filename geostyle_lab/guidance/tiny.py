"""A tiny SDXL-shaped model with random weights, written in diffusers layout.

:func:`build_tiny_sdxl` writes a folder that the real loading code
(:func:`geostyle_lab.guidance.sdxl_models.load_sdxl_components`,
``StableDiffusionXLPipeline.from_pretrained``)
reads exactly like a downloaded ``stabilityai/stable-diffusion-xl-base-1.0``::

    folder/
      model_index.json
      unet/            UNet2DConditionModel, addition_embed_type="text_time"
      vae/             AutoencoderKL, 4 latent channels, downsampling factor 8, scaling_factor 0.13025
      text_encoder/    CLIPTextModel
      text_encoder_2/  CLIPTextModelWithProjection
      tokenizer/       CLIPTokenizer (vocab.json + merges.txt written here, plus tokenizer.json)
      tokenizer_2/     same vocabulary
      scheduler/       DDPMScheduler with SDXL's scaled-linear schedule

The weights are random, so the model generates noise; it exists so that SDS, LoRA loading, LoRA
training and encoder fitting run offline in tests and notebooks, in seconds on a CPU. The wiring
matches SDXL: the UNet's cross-attention width is the concatenated width of the two text encoders,
and its ``projection_class_embeddings_input_dim`` is the pooled projection width of
``text_encoder_2`` plus ``6 * addition_time_embed_dim`` (the six SDXL time ids).

See notebooks/01_style_extraction.ipynb.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from geostyle_lab.errors import ConfigError
from geostyle_lab.guidance import hf

__all__ = ["TINY_WORDS", "build_tiny_sdxl", "tiny_sdxl_configs", "write_clip_vocabulary"]

#: Whole words of the tiny vocabulary (anything else is tokenized byte by byte).
TINY_WORDS = (
    "a", "an", "the", "tok", "photo", "of", "style", "sculpture", "giraffe", "horse", "chair",
    "statue", "in", "view", "front", "side", "back", "clay", "render",
)  # fmt: skip

#: SDXL's six micro-conditioning time ids: (original size, crop top-left, target size).
NUM_TIME_IDS = 6


def _bytes_to_unicode() -> dict[int, str]:
    """GPT-2 / CLIP byte-level alphabet: every byte maps to a printable unicode character."""
    bs = (
        list(range(ord("!"), ord("~") + 1))
        + list(range(ord("¡"), ord("¬") + 1))
        + list(range(ord("®"), ord("ÿ") + 1))
    )
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs]))


def write_clip_vocabulary(folder: str | Path, words=TINY_WORDS, model_max_length: int = 77) -> int:
    """Write a CLIP byte-level BPE vocabulary (``vocab.json``, ``merges.txt``, ``tokenizer_config.json``).

    The vocabulary holds the 256 byte symbols (with and without the ``</w>`` end-of-word marker),
    the merges that build each of ``words`` left to right, and the two special tokens at the end
    (``<|startoftext|>``, ``<|endoftext|>``), like the real CLIP vocabulary. Returns its size.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    alphabet = [_bytes_to_unicode()[b] for b in range(256)]
    vocab: dict[str, int] = {}
    for c in alphabet:
        vocab.setdefault(c, len(vocab))
    for c in alphabet:
        vocab.setdefault(c + "</w>", len(vocab))
    merges: list[str] = []
    for word in words:
        symbols = list(word[:-1]) + [word[-1] + "</w>"]
        current = symbols[0]
        for symbol in symbols[1:]:
            merge = f"{current} {symbol}"
            if merge not in merges:
                merges.append(merge)
            current += symbol
            vocab.setdefault(current, len(vocab))
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(merges) + "\n")
    config = {"tokenizer_class": "CLIPTokenizer", "model_max_length": model_max_length}
    (folder / "tokenizer_config.json").write_text(json.dumps(config, indent=2))
    return len(vocab)


def tiny_sdxl_configs(vocab_size: int, text_width: int = 32, time_embed_dim: int = 8) -> dict[str, dict]:
    """Configs of the tiny components, keyed by component name.

    ``text_width`` is the hidden and projection width of both CLIP encoders; the UNet's
    ``cross_attention_dim`` is ``2 * text_width`` (the two encoders' penultimate hidden states are
    concatenated) and ``projection_class_embeddings_input_dim = text_width + 6 * time_embed_dim``.
    """
    clip = dict(
        vocab_size=vocab_size,
        hidden_size=text_width,
        intermediate_size=2 * text_width,
        projection_dim=text_width,
        num_hidden_layers=3,
        num_attention_heads=4,
        max_position_embeddings=77,
        hidden_act="gelu",
        bos_token_id=vocab_size - 2,
        eos_token_id=vocab_size - 1,
        pad_token_id=vocab_size - 1,
    )
    unet = dict(
        sample_size=16,
        in_channels=4,
        out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        block_out_channels=(16, 32),
        layers_per_block=1,
        attention_head_dim=(2, 4),
        transformer_layers_per_block=(1, 1),
        norm_num_groups=8,
        use_linear_projection=True,
        cross_attention_dim=2 * text_width,
        addition_embed_type="text_time",
        addition_time_embed_dim=time_embed_dim,
        projection_class_embeddings_input_dim=text_width + NUM_TIME_IDS * time_embed_dim,
    )
    vae = dict(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(8, 8, 16, 16),
        layers_per_block=1,
        norm_num_groups=4,
        latent_channels=4,
        sample_size=128,
        scaling_factor=0.13025,
    )
    scheduler = dict(
        num_train_timesteps=1000,
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        prediction_type="epsilon",
        clip_sample=False,
        steps_offset=1,
        timestep_spacing="leading",
    )
    return {"text_encoder": clip, "text_encoder_2": clip, "unet": unet, "vae": vae, "scheduler": scheduler}


def build_tiny_sdxl(folder: str | Path, seed: int = 0, overwrite: bool = False) -> Path:
    """Write a tiny random-weight SDXL model in diffusers layout to ``folder`` and return its path.

    Deterministic for a given ``seed`` (the global torch RNG is left untouched). A non-empty
    ``folder`` is refused unless ``overwrite=True``. Takes about a second on a CPU; the folder is
    about 2 MB. See notebooks/01_style_extraction.ipynb.
    """
    diffusers = hf.diffusers()
    AutoencoderKL, DDPMScheduler, StableDiffusionXLPipeline, UNet2DConditionModel = (
        diffusers.AutoencoderKL,
        diffusers.DDPMScheduler,
        diffusers.StableDiffusionXLPipeline,
        diffusers.UNet2DConditionModel,
    )
    transformers = hf.transformers()
    CLIPTextConfig, CLIPTextModel, CLIPTextModelWithProjection, CLIPTokenizer = (
        transformers.CLIPTextConfig,
        transformers.CLIPTextModel,
        transformers.CLIPTextModelWithProjection,
        transformers.CLIPTokenizer,
    )

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{folder}: exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()) and not overwrite:
        raise ConfigError(f"{folder}: folder exists and is not empty (pass overwrite=True to replace it)")
    folder.mkdir(parents=True, exist_ok=True)

    vocab_size = write_clip_vocabulary(folder / "tokenizer")
    write_clip_vocabulary(folder / "tokenizer_2")
    configs = tiny_sdxl_configs(vocab_size)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        unet = UNet2DConditionModel(**configs["unet"])
        vae = AutoencoderKL(**configs["vae"])
        text_encoder = CLIPTextModel(CLIPTextConfig(**configs["text_encoder"]))
        text_encoder_2 = CLIPTextModelWithProjection(CLIPTextConfig(**configs["text_encoder_2"]))
    pipe = StableDiffusionXLPipeline(
        vae=vae,
        text_encoder=text_encoder,
        text_encoder_2=text_encoder_2,
        tokenizer=CLIPTokenizer.from_pretrained(folder / "tokenizer"),
        tokenizer_2=CLIPTokenizer.from_pretrained(folder / "tokenizer_2"),
        unet=unet,
        scheduler=DDPMScheduler(**configs["scheduler"]),
        force_zeros_for_empty_prompt=True,
    )
    pipe.save_pretrained(folder, safe_serialization=True)
    return folder
