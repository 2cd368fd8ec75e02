#!/usr/bin/env python3
"""Builds the backbone parity fixture: a random-initialised tiny PaliGemma made by Hugging Face
transformers, three images, a prompt, and the last hidden state transformers computes for them.

Run by hand, once (`pip install torch transformers safetensors pillow`), then commit the output:

    cargo run -p bridgevla -- preset tiny --out /tmp/tiny
    python3 scripts/make_parity_fixture.py /tmp/tiny crates/bridgevla-model/tests/fixtures/tiny-paligemma

The Rust test `tests/parity.rs` loads the checkpoint with bridgevla-model and compares the hidden
states of every image and prefix position. Tests and CI never need Python.
"""
import json
import pathlib
import shutil
import sys

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from tokenizers import Tokenizer
from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

PROMPT = "put the red block in the green plate"


def main(preset_dir: str, out_dir: str) -> None:
    preset = pathlib.Path(preset_dir)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    raw = json.loads((preset / "config.json").read_text())
    config = PaliGemmaConfig(**{k: v for k, v in raw.items() if k != "bridgevla"})
    torch.manual_seed(20261212)
    model = PaliGemmaForConditionalGeneration(config).eval()
    # Non-trivial values everywhere (default init leaves norms at 1 / 0 and biases at 0).
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p) * 0.2)
    model.save_pretrained(out, safe_serialization=True)
    # Keep our own section in the saved config (transformers drops unknown keys).
    saved = json.loads((out / "config.json").read_text())
    saved["bridgevla"] = raw["bridgevla"]
    (out / "config.json").write_text(json.dumps(saved, indent=2))
    shutil.copy(preset / "tokenizer.json", out / "tokenizer.json")

    size = config.vision_config.image_size
    rng = np.random.default_rng(7)
    views = []
    for i in range(3):
        img = rng.integers(0, 256, size=(size, size, 3), dtype=np.uint8)
        Image.fromarray(img).save(out / f"view{i}.png")
        views.append(img)
    pixels = torch.tensor(np.stack(views), dtype=torch.float32).permute(0, 3, 1, 2) / 255.0
    pixels = (pixels - 0.5) / 0.5

    tok = Tokenizer.from_file(str(out / "tokenizer.json"))
    text_ids = [config.bos_token_id] + tok.encode(PROMPT + "\n", add_special_tokens=False).ids
    n_img = 3 * (size // config.vision_config.patch_size) ** 2
    ids = torch.tensor([[config.image_token_index] * n_img + text_ids])
    zeros = torch.zeros_like(ids)
    with torch.no_grad():
        hidden = model.model(input_ids=ids, pixel_values=pixels, token_type_ids=zeros).last_hidden_state
        # The prefix must be bidirectional: changing the last token changes the first position.
        ids2 = ids.clone()
        ids2[0, -1] = (ids2[0, -1] + 1) % config.text_config.vocab_size
        hidden2 = model.model(input_ids=ids2, pixel_values=pixels, token_type_ids=zeros).last_hidden_state
    assert not torch.allclose(hidden[0, 0], hidden2[0, 0]), "attention is not bidirectional"
    save_file({"hidden": hidden.contiguous(), "input_ids": ids.to(torch.int64)}, str(out / "expected.safetensors"))
    (out / "prompt.txt").write_text(PROMPT)
    import transformers
    (out / "README.md").write_text(
        f"Made by scripts/make_parity_fixture.py with transformers {transformers.__version__}, "
        f"torch {torch.__version__}. Prompt: {PROMPT!r}. hidden: {list(hidden.shape)}.\n")
    print(f"wrote {out}: hidden {list(hidden.shape)}, ids {ids.tolist()}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
