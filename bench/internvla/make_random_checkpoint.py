"""Random weights in InternVLA-A1-3B's real shapes and upstream's parameter names, as an
upstream checkpoint directory (bf16 shards and their index), for the real-size benchmark.
Never committed (6.6 GB). Names and shapes are written out here from upstream's modules,
independently of robofl's mapping, so loading them also checks that mapping at full size.

    python3 -m venv /tmp/bench-venv && /tmp/bench-venv/bin/pip install numpy
    /tmp/bench-venv/bin/python bench/internvla/make_random_checkpoint.py /tmp/internvla-a1-3b-random

Of the Cosmos tokenizer, the encoder (CI8x8's network) and its Haar buffer are written;
the decoder is not (robofl reads past it).
"""
import json
import os
import sys

import numpy as np

LAYERS, VOCAB = 28, 151936
VLM = dict(hidden=2048, mlp=6144)
EXPERT = dict(hidden=1024, mlp=3072)
HEADS, KV_HEADS, HEAD_DIM = 16, 8, 128
VISION = dict(depth=24, hidden=1024, mlp=4096, patch=16, temporal=2, merge=2, positions=2304, deepstack=3)
STATE, ACTION, LATENT, SCALE = 32, 32, 16, 8
COSMOS = dict(channels=128, mult=[2, 4, 4], res_blocks=2, attn=[32], resolution=1024, patch=4, downsamples=1)
SHARD_BYTES = 2 << 30


def shapes():
    out = []

    def linear(name, d_in, d_out, bias=True):
        out.append((f"{name}.weight", (d_out, d_in)))
        if bias:
            out.append((f"{name}.bias", (d_out,)))

    def norm(name, width, bias=True):
        out.append((f"{name}.weight", (width,)))
        if bias:
            out.append((f"{name}.bias", (width,)))

    v = VISION
    vis = "model.qwen3_vl_with_expert.und_expert.model.visual"
    d, merged = v["hidden"], v["hidden"] * v["merge"] ** 2
    out.append((f"{vis}.patch_embed.proj.weight", (d, 3, v["temporal"], v["patch"], v["patch"])))
    out.append((f"{vis}.patch_embed.proj.bias", (d,)))
    out.append((f"{vis}.pos_embed.weight", (v["positions"], d)))
    for i in range(v["depth"]):
        b = f"{vis}.blocks.{i}"
        norm(f"{b}.norm1", d)
        norm(f"{b}.norm2", d)
        linear(f"{b}.attn.qkv", d, 3 * d)
        linear(f"{b}.attn.proj", d, d)
        linear(f"{b}.mlp.linear_fc1", d, v["mlp"])
        linear(f"{b}.mlp.linear_fc2", v["mlp"], d)
    for m, width in [(f"{vis}.merger", d)] + [(f"{vis}.deepstack_merger_list.{k}", merged) for k in range(v["deepstack"])]:
        norm(f"{m}.norm", width)
        linear(f"{m}.linear_fc1", merged, merged)
        linear(f"{m}.linear_fc2", merged, VLM["hidden"])
    roots = [("model.qwen3_vl_with_expert.und_expert.model.language_model", VLM),
             ("model.qwen3_vl_with_expert.gen_expert", EXPERT),
             ("model.qwen3_vl_with_expert.act_expert", EXPERT)]
    for root, dims in roots:
        h, m = dims["hidden"], dims["mlp"]
        for layer in range(LAYERS):
            p = f"{root}.layers.{layer}"
            norm(f"{p}.input_layernorm", h, bias=False)
            norm(f"{p}.post_attention_layernorm", h, bias=False)
            linear(f"{p}.self_attn.q_proj", h, HEADS * HEAD_DIM, bias=False)
            linear(f"{p}.self_attn.k_proj", h, KV_HEADS * HEAD_DIM, bias=False)
            linear(f"{p}.self_attn.v_proj", h, KV_HEADS * HEAD_DIM, bias=False)
            linear(f"{p}.self_attn.o_proj", HEADS * HEAD_DIM, h, bias=False)
            norm(f"{p}.self_attn.q_norm", HEAD_DIM, bias=False)
            norm(f"{p}.self_attn.k_norm", HEAD_DIM, bias=False)
            linear(f"{p}.mlp.gate_proj", h, m, bias=False)
            linear(f"{p}.mlp.up_proj", h, m, bias=False)
            linear(f"{p}.mlp.down_proj", m, h, bias=False)
        norm(f"{root}.norm", h, bias=False)
    out.append(("model.qwen3_vl_with_expert.und_expert.lm_head.weight", (VOCAB, VLM["hidden"])))
    g = EXPERT["hidden"]
    out.append(("model.cosmos_in_proj.weight", (g, LATENT, 1, 1)))
    out.append(("model.cosmos_in_proj.bias", (g,)))
    out.append(("model.downsample_conv.weight", (g, g, SCALE, SCALE)))
    out.append(("model.downsample_conv.bias", (g,)))
    out.append(("model.upsample_conv.weight", (g, g, SCALE, SCALE)))
    out.append(("model.upsample_conv.bias", (g,)))
    norm("model.cosmos_out_layer_norm", g)
    linear("model.cosmos_out_proj", g, LATENT)
    linear("model.state_proj", STATE, g)
    linear("model.action_in_proj", ACTION, g)
    linear("model.action_out_proj", g, ACTION)
    linear("model.action_time_mlp_in", 2 * g, g)
    linear("model.action_time_mlp_out", g, g)

    def conv(name, c_in, c_out, k):
        out.append((f"{name}.weight", (c_out, c_in, k, k)))
        out.append((f"{name}.bias", (c_out,)))

    def resnet(name, c_in, c_out):
        norm(f"{name}.norm1", c_in)
        conv(f"{name}.conv1", c_in, c_out, 3)
        norm(f"{name}.norm2", c_out)
        conv(f"{name}.conv2", c_out, c_out, 3)
        if c_in != c_out:
            conv(f"{name}.nin_shortcut", c_in, c_out, 1)

    def attention(name, c):
        norm(f"{name}.norm", c)
        for part in ("q", "k", "v", "proj_out"):
            conv(f"{name}.{part}", c, c, 1)

    c = COSMOS
    enc = "model.cosmos._enc_model.encoder"
    conv(f"{enc}.conv_in", 3 * c["patch"] ** 2, c["channels"], 3)
    res, in_mult = c["resolution"] // c["patch"], 1
    for level, mult in enumerate(c["mult"]):
        block_in, block_out = c["channels"] * in_mult, c["channels"] * mult
        for i in range(c["res_blocks"]):
            resnet(f"{enc}.down.{level}.block.{i}", block_in, block_out)
            block_in = block_out
            if res in c["attn"]:
                attention(f"{enc}.down.{level}.attn.{i}", block_in)
        if level < c["downsamples"]:
            conv(f"{enc}.down.{level}.downsample.conv", block_in, block_in, 3)
            res //= 2
        in_mult = mult
    resnet(f"{enc}.mid.block_1", block_in, block_in)
    attention(f"{enc}.mid.attn_1", block_in)
    resnet(f"{enc}.mid.block_2", block_in, block_in)
    norm(f"{enc}.norm_out", block_in)
    conv(f"{enc}.conv_out", block_in, LATENT, 3)
    conv("model.cosmos._enc_model.quant_conv", LATENT, LATENT, 1)
    out.append(("model.cosmos._enc_model.encoder.patcher.wavelets", (2,)))
    return out


def values(rng, name, shape):
    if name.endswith("patcher.wavelets"):
        return np.full(shape, 1 / np.sqrt(2), dtype=np.float32)
    if len(shape) == 1:
        base = 1.0 if "norm" in name else 0.0
        return (base + 0.02 * rng.standard_normal(shape, dtype=np.float32)).astype(np.float32)
    fan_in = int(np.prod(shape[1:]))
    return rng.standard_normal(shape, dtype=np.float32) * np.float32(1.0 / np.sqrt(fan_in))


def bf16_bytes(x):
    return (x.reshape(-1).view(np.uint32) >> 16).astype(np.uint16).tobytes()


def main():
    out_dir = sys.argv[1]
    os.makedirs(out_dir, exist_ok=True)
    tensors = shapes()
    shards, current, size = [], [], 0
    for name, shape in tensors:
        n = 2 * int(np.prod(shape))
        if current and size + n > SHARD_BYTES:
            shards.append(current)
            current, size = [], 0
        current.append((name, shape))
        size += n
    shards.append(current)
    rng = np.random.default_rng(0)
    weight_map = {}
    total = 0
    for i, shard in enumerate(shards):
        file = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        header, offset = {}, 0
        for name, shape in shard:
            n = 2 * int(np.prod(shape))
            header[name] = {"dtype": "BF16", "shape": list(shape), "data_offsets": [offset, offset + n]}
            offset += n
            weight_map[name] = file
        text = json.dumps(header).encode()
        text += b" " * (-len(text) % 8)
        with open(os.path.join(out_dir, file), "wb") as f:
            f.write(len(text).to_bytes(8, "little"))
            f.write(text)
            for name, shape in shard:
                f.write(bf16_bytes(values(rng, name, shape)))
        total += offset
        print(f"{file}: {len(shard)} tensors, {offset / 2**30:.2f} GiB", flush=True)
    with open(os.path.join(out_dir, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f)
    params = sum(int(np.prod(s)) for _, s in tensors)
    cosmos = sum(int(np.prod(s)) for n, s in tensors if ".cosmos." in n)
    print(f"{len(tensors)} tensors, {params:,} parameters ({cosmos:,} in the Cosmos encoder), "
          f"{total / 2**30:.2f} GiB in {len(shards)} shards")


if __name__ == "__main__":
    main()
