#!/usr/bin/env python3
"""Peer benchmark: the `small` (or `tiny`) preset's network in PyTorch, timed on the same shapes
as `bridgevla bench --training` (batch 8, three views, place_block_in_plate's first instruction
through the preset's tokenizer.json, so both sides see the same prompt length; a training step is
pass 1 + pass 2 forward, heatmap CE on both, action-head CE, backward, AdamW).

The backbone is transformers' PaliGemma built from the preset's config.json (the same
architecture bridgevla-model matches to 1e-4); the heads follow bridgevla-model's heads.rs.
PyTorch comes from PyPI by hand (`pip install torch transformers`); tests never need it.

    cargo run --release -p bridgevla -- preset small --out /tmp/small
    python3 bench/peer/torch_step.py /tmp/small [torch.json]
    cargo run --release -p bridgevla -- bench --training --preset small --batch 8 --json ours.json
"""
import json
import statistics
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from tokenizers import Tokenizer
from transformers import PaliGemmaConfig, PaliGemmaForConditionalGeneration

torch.set_num_threads(2)
BATCH, VIEWS = 8, 3
# What `bridgevla bench --training --task place_block_in_plate` encodes (bos + text + "\n").
INSTRUCTION = "place the red block in the cyan plate"


class Mlp(nn.Module):
    def __init__(self, inp, hidden, out):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(inp, hidden[0]), nn.ReLU(), nn.Linear(hidden[0], hidden[1]), nn.ReLU(),
                                 nn.Linear(hidden[1], out))

    def forward(self, x):
        return self.net(x)


class Heads(nn.Module):
    def __init__(self, d, factor, hidden, bins):
        super().__init__()
        self.f = factor
        self.low = nn.Sequential(nn.Conv2d(d, 2 * d, 3, padding=1), nn.ReLU(), nn.Conv2d(2 * d, 2 * d, 3, padding=1),
                                 nn.ReLU(), nn.Conv2d(2 * d, 1, 3, padding=1))
        self.mask = nn.Sequential(nn.Conv2d(d, 2 * d, 3, padding=1), nn.ReLU(), nn.Conv2d(2 * d, factor * factor * 9, 1))
        feat = VIEWS * 2 * d
        self.gripper, self.collision = Mlp(feat, hidden, 2), Mlp(feat, hidden, 2)
        self.norm = nn.BatchNorm1d(feat)
        self.rot = nn.ModuleList([Mlp(feat, hidden, bins) for _ in range(3)])

    def heatmap(self, tokens):
        n, _, g, _ = tokens.shape
        f = self.f
        low = self.low(tokens)
        mask = torch.softmax((0.1 * self.mask(tokens)).view(n, 9, f, f, g, g), dim=1)
        up = F.unfold(low, 3, padding=1).view(n, 9, 1, 1, g, g)
        return (mask * up).sum(1).permute(0, 3, 1, 4, 2).reshape(n, g * f, g * f)

    def actions(self, tokens, bins):
        b = tokens.shape[0]
        flat = tokens.flatten(2)  # [B*V, D, g*g]
        glob = flat.max(-1).values
        local = flat[:, :, 0]  # sampling cost is negligible either way
        feat = torch.cat([glob, local], -1).view(b // VIEWS, -1)
        f = self.norm(feat)
        rx = self.rot[0](f)
        ry = self.rot[1](f)
        rz = self.rot[2](f)
        return rx, ry, rz, self.gripper(feat), self.collision(feat)


def main(preset_dir):
    raw = json.loads(open(f"{preset_dir}/config.json").read())
    config = PaliGemmaConfig(**{k: v for k, v in raw.items() if k != "bridgevla"})
    vc, tc = config.vision_config, config.text_config
    g = vc.image_size // vc.patch_size
    model = PaliGemmaForConditionalGeneration(config).model
    heads = Heads(tc.hidden_size, vc.patch_size, raw["bridgevla"]["head_hidden"], raw["bridgevla"]["rotation_bins"])
    params = list(model.parameters()) + list(heads.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4)
    pixels = torch.randn(BATCH * VIEWS, 3, vc.image_size, vc.image_size) * 0.5
    n_img = VIEWS * g * g
    # The gripper is open in the benchmark's first observation.
    text = INSTRUCTION + (". gripper open" if raw["bridgevla"].get("gripper_state_prompt") else "")
    prompt = 1 + len(Tokenizer.from_file(f"{preset_dir}/tokenizer.json").encode(text + "\n", add_special_tokens=False).ids)
    ids = torch.cat([torch.full((BATCH, n_img), config.image_token_index), torch.full((BATCH, prompt), 40)], 1)
    ids[:, n_img] = config.bos_token_id
    zeros = torch.zeros_like(ids)
    target = torch.softmax(torch.randn(BATCH * VIEWS, (g * vc.patch_size) ** 2), -1)
    labels = torch.zeros(BATCH, dtype=torch.long)

    def one_pass():
        hidden = model(input_ids=ids, pixel_values=pixels, token_type_ids=zeros).last_hidden_state
        tokens = hidden[:, :n_img].reshape(BATCH, VIEWS, g, g, -1).permute(0, 1, 4, 2, 3).reshape(BATCH * VIEWS, -1, g, g)
        hm = heads.heatmap(tokens).flatten(1)
        return tokens, -(target * F.log_softmax(hm, -1)).sum(-1).mean()

    def step():
        _, l1 = one_pass()
        tokens, l2 = one_pass()
        outs = heads.actions(tokens, None)
        loss = l1 + l2 + sum(F.cross_entropy(o, labels) for o in outs)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def timed(fn, reps):
        fn()
        times = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    def backbone():
        return model(input_ids=ids, pixel_values=pixels, token_type_ids=zeros).last_hidden_state

    backbone_opt = torch.optim.AdamW(list(model.parameters()), lr=1e-4)

    def backbone_step():
        loss = backbone().pow(2).mean()
        backbone_opt.zero_grad()
        loss.backward()
        backbone_opt.step()

    with torch.no_grad():
        fwd = timed(backbone, 10)
    backbone_train = timed(backbone_step, 5)
    train = timed(step, 5)
    result = {
        "preset": raw.get("bridgevla", {}).get("name", preset_dir),
        "batch": BATCH,
        "backbone_forward_ms": fwd * 1e3,
        "backbone_train_step_ms": backbone_train * 1e3,
        "full_train_step_ms": train * 1e3,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }
    # The same table as `bridgevla bench --training`.
    print(f"training, torch {torch.__version__}, batch {BATCH} (two-pass samples), median:")
    print(f"  backbone forward          {result['backbone_forward_ms']:9.1f} ms")
    print(f"  backbone train step       {result['backbone_train_step_ms']:9.1f} ms")
    print(f"  full two-pass train step  {result['full_train_step_ms']:9.1f} ms")
    if len(sys.argv) > 2:
        with open(sys.argv[2], "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main(sys.argv[1])
