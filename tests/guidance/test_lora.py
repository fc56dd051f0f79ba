"""DreamBooth LoRA training and LoRA loading on the tiny SDXL model (offline, CPU, 1–2 steps)."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file

from geostyle_lab.cli import main
from geostyle_lab.errors import ConfigError, GuidanceError
from geostyle_lab.guidance.lora import LORA_WEIGHT_NAME, train_style_lora
from geostyle_lab.guidance.sdxl import SDXLGuidance
from geostyle_lab.guidance.sdxl_models import load_sdxl_components

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def style_images(n=3, h=40, w=48):
    return torch.rand(n, 3, h, w, generator=gen(0))


def unet_inputs(batch=1):
    g = gen(1)
    z = torch.randn(batch, 4, 8, 8, generator=g)
    emb = torch.randn(batch, 77, 64, generator=g)
    pooled = torch.randn(batch, 32, generator=g)
    ids = torch.tensor([[32.0, 32, 0, 0, 32, 32]]).repeat(batch, 1)
    return z, torch.tensor([500] * batch), emb, {"text_embeds": pooled, "time_ids": ids}


def unet_out(unet):
    z, t, emb, cond = unet_inputs()
    with torch.no_grad():
        return unet(z, t, encoder_hidden_states=emb, added_cond_kwargs=cond).sample


@pytest.fixture(scope="module")
def trained(tiny_sdxl_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("lora") / "style"
    result = train_style_lora(style_images(), tiny_sdxl_dir, rank=4, steps=2, lr=1e-3, resolution=32,
                              out_dir=out, checkpoint_every=1, device="cpu")  # fmt: skip
    return result, out


def test_training_writes_changed_lora_weights(trained):
    result, out = trained
    assert len(result.losses) == 2 and all(torch.isfinite(torch.tensor(result.losses)))
    assert result.path == out / LORA_WEIGHT_NAME and result.path.is_file()
    assert (out / "checkpoint-1" / LORA_WEIGHT_NAME).is_file() and (out / "train_config.json").is_file()
    sd = load_file(result.path)
    assert set(sd) == set(result.state_dict)
    for k in sd:
        torch.testing.assert_close(sd[k], result.state_dict[k])
    ups = [k for k in sd if k.endswith("lora.up.weight")]
    downs = [k for k in sd if k.endswith("lora.down.weight")]
    assert ups and len(ups) == len(downs) and all(k.startswith("unet.") for k in sd)
    # gaussian init has lora_B = 0: two steps moved every up matrix off zero
    assert all(sd[k].abs().max() > 0 for k in ups)
    assert {k.split(".")[-4] for k in downs} <= {"to_q", "to_k", "to_v", "0"}  # to_out.0
    assert sd[downs[0]].shape[0] == 4  # rank
    # the checkpoint after step 1 differs from the final weights
    ck = load_file(out / "checkpoint-1" / LORA_WEIGHT_NAME)
    assert any(not torch.equal(ck[k], sd[k]) for k in ups)


def test_saved_lora_loads_with_diffusers(trained, tiny_sdxl_dir):
    from diffusers import StableDiffusionXLPipeline

    result, out = trained
    pipe = StableDiffusionXLPipeline.from_pretrained(tiny_sdxl_dir, local_files_only=True)
    before = unet_out(pipe.unet)
    pipe.load_lora_weights(str(out))
    after = unet_out(pipe.unet)
    assert (after - before).abs().max() > 1e-5
    # one adapted layer, written out: W x + (up @ down) x  (lora_alpha = rank: scale 1)
    sd = load_file(result.path)
    name = "down_blocks.1.attentions.0.transformer_blocks.0.attn1.to_q"
    layer = pipe.unet.get_submodule(name)
    x = torch.randn(5, layer.in_features, generator=gen(2))
    delta = sd[f"unet.{name}.lora.up.weight"] @ sd[f"unet.{name}.lora.down.weight"]
    with torch.no_grad():
        torch.testing.assert_close(layer(x), layer.base_layer(x) + x @ delta.T)


def test_guidance_lora_scale(trained, tiny_sdxl_dir):
    result, out = trained
    z = torch.randn(1, 4, 8, 8, generator=gen(3))
    t = torch.tensor([300])
    base = SDXLGuidance(tiny_sdxl_dir, encoder="vae", device="cpu").predict_noise(z, t)
    # three guidances sharing one set of components: no LoRA, the LoRA at 0 and at 1
    c = load_sdxl_components(tiny_sdxl_dir, device="cpu")
    plain = SDXLGuidance(c, encoder="vae")
    g0 = SDXLGuidance(c, lora=result.path, lora_scale=0.0, encoder="vae")
    g1 = SDXLGuidance(c, lora=out, lora_scale=1.0, encoder="vae")
    assert g0.lora_layers == g1.lora_layers == sum(1 for k in result.state_dict if "lora.down" in k)
    assert g0.lora_adapter != g1.lora_adapter
    e1, e0, e_plain = g1.predict_noise(z, t), g0.predict_noise(z, t), plain.predict_noise(z, t)
    torch.testing.assert_close(e0, base)
    torch.testing.assert_close(e_plain, base)
    assert (e1 - e0).abs().max() > 1e-3  # CFG 100 amplifies the LoRA's effect
    torch.testing.assert_close(g1.predict_noise(z, t), e1)  # switching back re-applies its LoRA
    g0.set_lora_scale(1.0)
    torch.testing.assert_close(g0.predict_noise(z, t), e1)
    # an in-memory state dict loads too
    gm = SDXLGuidance(c, lora=result.state_dict, encoder="vae")
    torch.testing.assert_close(gm.predict_noise(z, t), e1)


def test_text_encoder_lora_and_components_left_clean(tiny_sdxl_dir, tmp_path):
    c = load_sdxl_components(tiny_sdxl_dir, device="cpu")
    before = unet_out(c.unet)
    result = train_style_lora(style_images(2, 32, 32), c, rank=2, steps=1, lr=1e-3, resolution=32,
                              train_text_encoder=True, random_flip=False, center_crop=False,
                              gradient_checkpointing=True, out_dir=tmp_path / "te")  # fmt: skip
    # the passed components are as before: no adapter left, frozen, same output
    assert not getattr(c.unet, "peft_config", None)
    assert not any(p.requires_grad for p in c.unet.parameters())
    torch.testing.assert_close(unet_out(c.unet), before)
    keys = set(result.state_dict)
    assert any(k.startswith("text_encoder.text_model.encoder.layers.") for k in keys)  # transformers-4 layout
    assert any(k.startswith("text_encoder_2.text_model.encoder.layers.") for k in keys)
    guidance = SDXLGuidance(c, lora=result.path, encoder="vae")
    n_unet = sum(1 for k in keys if k.startswith("unet.") and "lora.down" in k)
    assert guidance.lora_layers > n_unet  # text-encoder layers matched as well
    e1, _ = guidance.text_embeddings()
    guidance.set_lora_scale(0.0)
    e0, _ = guidance.text_embeddings()
    assert (e1 - e0).abs().max() > 0


# -- bad input -----------------------------------------------------------------------------------


def test_bad_image_folders(tiny_sdxl_dir, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no images here")
    with pytest.raises(GuidanceError, match="no images"):
        train_style_lora(empty, tiny_sdxl_dir, steps=1, resolution=32, device="cpu")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.png").write_bytes(b"not a png at all")
    with pytest.raises(GuidanceError, match=r"a\.png: cannot read image"):
        train_style_lora(broken, tiny_sdxl_dir, steps=1, resolution=32, device="cpu")
    with pytest.raises(GuidanceError, match="not found"):
        train_style_lora(tmp_path / "missing", tiny_sdxl_dir, steps=1, resolution=32, device="cpu")
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("user file")
    with pytest.raises(ConfigError, match="not empty"):
        train_style_lora(style_images(), tiny_sdxl_dir, steps=1, resolution=32, out_dir=full, device="cpu")
    assert (full / "x").read_text() == "user file"


def test_cli_train_style(tiny_sdxl_dir, tmp_path, capsys):
    from PIL import Image

    empty = tmp_path / "empty"
    empty.mkdir()
    rc = main(
        ["train-style", "--model", str(tiny_sdxl_dir), "--images", str(empty), "--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "no images" in err
    images = tmp_path / "images"
    images.mkdir()
    for i in range(2):
        Image.fromarray((torch.rand(36, 30, 4, generator=gen(i)) * 255).byte().numpy(), "RGBA").save(
            images / f"{i}.png"
        )
    args = [
        "train-style",
        "--model",
        str(tiny_sdxl_dir),
        "--images",
        str(images),
        "--out",
        str(tmp_path / "o"),
    ]
    rc = main([*args, "--steps", "1", "--rank", "2", "--resolution", "32", "--device", "cpu"])
    assert rc == 0 and (tmp_path / "o" / LORA_WEIGHT_NAME).is_file()


def test_lora_that_does_not_fit_is_refused(trained, tiny_sdxl_dir, tmp_path):
    result, _ = trained
    c = load_sdxl_components(tiny_sdxl_dir, device="cpu")
    wrong_shape = {k: (torch.randn(v.shape[0], v.shape[1] + 3) if k.endswith("lora.down.weight") else v)
                   for k, v in result.state_dict.items()}  # fmt: skip
    save_file(wrong_shape, tmp_path / "shape.safetensors")
    unknown = {k.replace("mid_block", "mid_block_9"): v.clone() for k, v in result.state_dict.items()}
    save_file(unknown, tmp_path / "unknown.safetensors")
    save_file({"conv.weight": torch.randn(3, 3)}, tmp_path / "notlora.safetensors")
    (tmp_path / "garbage.safetensors").write_bytes(b"garbage")
    cases = [("shape", "does not fit"), ("unknown", "does not fit"), ("notlora", "no LoRA weights"),
             ("garbage", "cannot read"), ("absent", "not found")]  # fmt: skip
    for name, message in cases:
        with pytest.raises(GuidanceError, match=message):
            SDXLGuidance(c, lora=tmp_path / f"{name}.safetensors", encoder="vae")
    # failed loads leave nothing behind: the good LoRA still loads into the same components
    assert SDXLGuidance(c, lora=result.path, encoder="vae").lora_layers > 0


def test_training_recipes():
    """``kit`` is train_style_lora's defaults; ``official`` is the authors' train.sh."""
    import inspect

    from geostyle_lab.config import training_recipe

    defaults = {k: p.default for k, p in inspect.signature(train_style_lora).parameters.items()}
    kit = training_recipe("kit").kwargs()
    assert all(defaults[k] == v for k, v in kit.items())
    official = training_recipe("official")
    assert (official.resolution, official.center_crop, official.random_flip) == (512, False, False)
    assert official.train_text_encoder and official.text_encoder_lr == 5e-6
    assert official.text_encoder_weight_decay == 1e-3 and official.weight_decay == 1e-4
    assert (official.steps, official.rank, official.lr) == (800, 16, 1e-4)
    with pytest.raises(ConfigError, match="recipe"):
        training_recipe("paper")


def test_official_recipe_steps_the_text_encoders_at_their_own_rate(tiny_sdxl_dir, tmp_path):
    """One AdamW step from a zero LoRA ``up`` matrix moves each entry by exactly lr (Adam's first
    step is lr · g / (|g| + eps); weight decay of a zero weight is 0): 1e-4 in the UNet, 5e-6 in
    both text encoders with the official recipe."""
    import dataclasses

    from geostyle_lab.config import training_recipe

    recipe = dataclasses.replace(training_recipe("official"), steps=1, rank=2, resolution=32)
    result = train_style_lora(style_images(2, 32, 32), tiny_sdxl_dir, **recipe.kwargs(), device="cpu")
    ups = {prefix: max(float(v.abs().max()) for k, v in result.state_dict.items()
                       if k.startswith(prefix + ".") and k.endswith("up.weight"))
           for prefix in ("unet", "text_encoder", "text_encoder_2")}
    assert ups["unet"] == pytest.approx(1e-4, rel=1e-3)
    assert ups["text_encoder"] == pytest.approx(5e-6, rel=1e-3)
    assert ups["text_encoder_2"] == pytest.approx(5e-6, rel=1e-3)


def test_cli_official_recipe(tiny_sdxl_dir, tmp_path):
    import json

    images = tmp_path / "images"
    images.mkdir()
    from PIL import Image

    for i in range(2):
        pixels = (torch.rand(36, 30, 3, generator=gen(i)) * 255).byte().numpy()
        Image.fromarray(pixels).save(images / f"{i}.png")
    rc = main(["train-style", "--model", str(tiny_sdxl_dir), "--images", str(images), "--out",
               str(tmp_path / "o"), "--recipe", "official", "--steps", "1", "--rank", "2",
               "--resolution", "32", "--device", "cpu"])
    assert rc == 0
    config = json.loads((tmp_path / "o" / "train_config.json").read_text())
    assert config["resolution"] == 32 and config["train_text_encoder"] is True
    assert config["center_crop"] is False and config["random_flip"] is False
    assert config["text_encoder_lr"] == 5e-6 and config["text_encoder_weight_decay"] == 1e-3
