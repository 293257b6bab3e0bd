"""Parity fixture for robofl's InternVLA-A1 port, produced by upstream's own PyTorch code.

Builds a small random configuration of the InternVLA-A1-3B architecture (same modules,
few layers, small widths) from upstream's `modeling_internvla_a1.py` and its patched
transformers `modeling_qwen3_vl.py`, runs one training forward and one sampling from a
given noise, and writes:

    checkpoint/model.safetensors   weights in upstream's parameter names (f32)
    inputs.safetensors             the inputs, in `robofl parity`'s input names
    expected.safetensors           the intermediates, in `robofl parity`'s output names
    peft_adapter/                  a PEFT LoRA (random factors) on every adapted module and
                                   the action head as modules to save, made by `peft`
    expected_peft.safetensors      the same intermediates with that adapter attached

Run once, in a throwaway venv (never in CI):

    python3 -m venv /tmp/ref-venv
    /tmp/ref-venv/bin/pip install torch==2.7.1 transformers==4.57.1 safetensors numpy einops peft==0.17.1
    /tmp/ref-venv/bin/python tests/reference/internvla/make_fixture.py UPSTREAM_CHECKOUT \
        > tests/reference/internvla/make_fixture.out

UPSTREAM_CHECKOUT is a checkout of InternRobotics/InternVLA-A1 at the commit printed
below. Two stand-ins, both documented in docs/internvla.md:

- The Cosmos image tokenizer's TorchScript files cannot be downloaded here: a small random
  tokenizer of upstream's own network code (`cosmos_tokenizer/networks`) is traced into
  `encoder.jit` / `decoder.jit` and loaded by upstream's `ImageTokenizer` (on the CPU,
  which upstream's default device "cuda" is not). Upstream casts it to bf16; the fixture
  casts it back to f32 (the Haar buffer keeps its bf16 value 0.70703125) so that the
  port is checked in f32.
- `Qwen3VLForConditionalGeneration.from_pretrained` (a hub download) is replaced by the
  constructor on the same config, with the small sizes below written into it.
"""
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
import types

import numpy as np
import torch
import transformers
import safetensors
import peft
from safetensors.torch import save_file

UPSTREAM = os.path.abspath(sys.argv[1])
POLICY_DIR = os.path.join(UPSTREAM, "src/lerobot/policies/InternVLA_A1_3B")
OUT = os.path.dirname(os.path.abspath(__file__))

# The small configuration; tests/reference/internvla/tiny.toml states the same sizes.
VISION = dict(depth=3, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=4,
              temporal_patch_size=2, spatial_merge_size=2, out_hidden_size=64,
              num_position_embeddings=16, deepstack_visual_indexes=[0, 2])
TEXT = dict(num_hidden_layers=2, hidden_size=64, intermediate_size=128, num_attention_heads=4,
            num_key_value_heads=2, head_dim=32, vocab_size=512)
MROPE_SECTION = [6, 5, 5]
TOKENS = dict(image_token_id=500, video_token_id=501, vision_start_token_id=502,
              vision_end_token_id=503)
EXPERT = dict(hidden_size=32, intermediate_size=64)
CHUNK, STATE_DIM, ACTION_DIM, SCALE = 4, 8, 8, 8
BATCH, VIEWS, GRID, TEXT_LEN, CAMERA = 2, 3, 4, 8, 64
# A small Cosmos continuous image tokenizer of upstream's network (CI8x8 has channels 128,
# channels_mult [2, 4, 4], num_res_blocks 2, resolution 1024).
COSMOS = dict(attn_resolutions=[32], channels=32, channels_mult=[1, 2], dropout=0.0, in_channels=3,
              spatial_compression=8, num_res_blocks=1, out_channels=3, resolution=256, patch_size=4,
              patch_method="haar", latent_channels=16, z_channels=16, z_factor=1, name="CI",
              formulation="AE", encoder="Default", decoder="Default")


def install_patched_qwen3_vl():
    """Upstream's installation tutorial copies its patched Qwen3-VL over transformers'."""
    src = os.path.join(POLICY_DIR, "transformers_replace/models/qwen3_vl/modeling_qwen3_vl.py")
    dst = os.path.join(os.path.dirname(transformers.__file__), "models/qwen3_vl/modeling_qwen3_vl.py")
    shutil.copyfile(src, dst)


def stub(name, **attrs):
    module = types.ModuleType(name)
    module.__dict__.update(attrs)
    sys.modules[name] = module
    return module


def load_upstream():
    hf_home = tempfile.mkdtemp()
    os.makedirs(f"{hf_home}/hub/Cosmos-Tokenizer-CI8x8")

    for name in ["lerobot", "lerobot.policies", "lerobot.utils", "lerobot.policies.InternVLA_A1_3B"]:
        stub(name)
    # The tokenizer package itself is upstream's, imported from its files.
    stub("lerobot.policies.InternVLA_A1_3B.cosmos_tokenizer", __path__=[os.path.join(POLICY_DIR, "cosmos_tokenizer")])
    from lerobot.policies.InternVLA_A1_3B.cosmos_tokenizer.image_lib import ImageTokenizer as UpstreamTokenizer
    from lerobot.policies.InternVLA_A1_3B.cosmos_tokenizer.networks.continuous_image import ContinuousImageTokenizer

    network = ContinuousImageTokenizer(**COSMOS).eval()
    example = torch.zeros(1, 3, 256, 256)
    folder = f"{hf_home}/hub/Cosmos-Tokenizer-CI8x8"
    with torch.no_grad():
        torch.jit.trace(network.encoder_jit(), example).save(f"{folder}/encoder.jit")
        latent = network.encoder_jit()(example)[0]
        torch.jit.trace(network.decoder_jit(), latent).save(f"{folder}/decoder.jit")

    class ImageTokenizer(UpstreamTokenizer):
        def __init__(self, **kwargs):
            super().__init__(device="cpu", **kwargs)

    image_lib = sys.modules["lerobot.policies.InternVLA_A1_3B.cosmos_tokenizer.image_lib"]
    image_lib.ImageTokenizer = ImageTokenizer
    stub("lerobot.policies.InternVLA_A1_3B.configuration_internvla_a1", QwenA1Config=object)
    stub("lerobot.policies.pretrained", PreTrainedPolicy=torch.nn.Module)
    stub("lerobot.utils.utils", format_big_number=str)
    stub("lerobot.utils.constants", HF_HOME=hf_home, ACTION="action", OBS_STATE="observation.state",
         OBS_PREFIX="observation.", OBS_IMAGES="observation.images",
         OPENPI_ATTENTION_MASK_VALUE=-2.3819763e38)

    spec = importlib.util.spec_from_file_location("modeling_internvla_a1",
                                                  os.path.join(POLICY_DIR, "modeling_internvla_a1.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)

    def small_qwen_config(variant):
        layers = TEXT["num_hidden_layers"]
        common = dict(head_dim=TEXT["head_dim"], num_attention_heads=TEXT["num_attention_heads"],
                      num_hidden_layers=layers, num_key_value_heads=TEXT["num_key_value_heads"])
        if variant.startswith("qwen3_vl"):
            return mod.QwenConfig(hidden_size=TEXT["hidden_size"],
                                  intermediate_size=TEXT["intermediate_size"], **common)
        return mod.QwenConfig(**EXPERT, **common)

    mod.get_qwen_config = small_qwen_config

    def from_config(_name, config, **_):
        for key, value in VISION.items():
            setattr(config.vision_config, key, value)
        config.text_config.vocab_size = TEXT["vocab_size"]
        config.text_config.rope_scaling["mrope_section"] = MROPE_SECTION
        for key, value in TOKENS.items():
            setattr(config, key, value)
        return mod.Qwen3VLForConditionalGeneration(config)

    mod.Qwen3VLForConditionalGeneration.from_pretrained = staticmethod(from_config)
    return mod


def randomize(model, generator):
    """Replace transformers' init (norms at one, zero biases) by values that exercise every weight."""
    for name, p in model.named_parameters():
        if "norm" in name and p.ndim == 1:
            p.data = 1.0 + 0.2 * torch.randn(p.shape, generator=generator)
        elif p.ndim == 1:
            p.data = 0.1 * torch.randn(p.shape, generator=generator)
        else:
            fan_in = p[0].numel()
            p.data = torch.randn(p.shape, generator=generator) / np.sqrt(fan_in)


def build_inputs(generator):
    merged = (GRID // 2) ** 2
    patch_width = 3 * VISION["temporal_patch_size"] * VISION["patch_size"] ** 2
    pixel_values = torch.randn(BATCH * VIEWS * GRID * GRID, patch_width, generator=generator)
    image_grid_thw = torch.tensor([[1, GRID, GRID]] * (BATCH * VIEWS), dtype=torch.int64)
    img_masks = torch.tensor([[True, True, True], [True, False, True]])
    tokens, masks = [], []
    text_lengths = [5, 3]
    for b in range(BATCH):
        ids, mask = [], []
        for v in range(VIEWS):
            seen = int(img_masks[b, v])
            ids += [TOKENS["vision_start_token_id"]] + [TOKENS["image_token_id"]] * merged \
                + [TOKENS["vision_end_token_id"]]
            mask += [seen] * (merged + 2)
        words = torch.randint(0, 400, (text_lengths[b],), generator=generator).tolist()
        ids += words + [0] * (TEXT_LEN - len(words))
        mask += [1] * len(words) + [0] * (TEXT_LEN - len(words))
        tokens.append(ids)
        masks.append(mask)
    return {
        "pixel_values": pixel_values,
        "image_grid_thw": image_grid_thw,
        "lang_tokens": torch.tensor(tokens, dtype=torch.int64),
        "lang_masks": torch.tensor(masks, dtype=torch.bool),
        "img_masks": img_masks,
        "images": torch.rand(BATCH, VIEWS, 3, 3, CAMERA, CAMERA, generator=generator),
        "state": torch.randn(BATCH, STATE_DIM, generator=generator),
        "actions": torch.randn(BATCH, CHUNK, ACTION_DIM, generator=generator),
        "noise": torch.randn(BATCH, CHUNK, ACTION_DIM, generator=generator),
        "time": torch.tensor([0.3, 0.85]),
        "sample_noise": torch.randn(BATCH, CHUNK, ACTION_DIM, generator=generator),
    }


def run_all(mod, model, inputs):
    """Every intermediate `robofl parity` names, from upstream's modules."""
    expected = {}
    with torch.no_grad():
        expected["cosmos.latents"] = model.get_cosmos_features(inputs["images"])
    vlm = model.qwen3_vl_with_expert.und_expert
    features, deepstack = vlm.visual(inputs["pixel_values"], inputs["image_grid_thw"])
    expected["vision.features"] = features
    for i, d in enumerate(deepstack):
        expected[f"vision.deepstack.{i}"] = d

    layer_outputs = []
    original_layer = mod.compute_layer_complete

    def recording_layer(*args, **kwargs):
        out = original_layer(*args, **kwargs)
        layer_outputs.append([o.detach().clone() for o in out])
        return out

    mod.compute_layer_complete = recording_layer
    captured = {}
    original_forward = model.qwen3_vl_with_expert.forward

    def recording_forward(**kwargs):
        if all(e is not None for e in kwargs["inputs_embeds"]):
            captured["position_ids"] = kwargs["position_ids"].clone()
            captured["embeds"] = [e.detach().clone() for e in kwargs["inputs_embeds"]]
        outs, cache = original_forward(**kwargs)
        if all(e is not None for e in kwargs["inputs_embeds"]):
            captured["final"] = [o.detach().clone() for o in outs]
        return outs, cache

    model.qwen3_vl_with_expert.forward = recording_forward
    original_decode = model.decode_cosmos

    def recording_decode(middle):
        out = original_decode(middle)
        captured["pred_latents"] = out.detach().clone()
        return out

    model.decode_cosmos = recording_decode
    with torch.no_grad():
        loss_action, loss_gen = model.forward(
            inputs["images"], inputs["img_masks"], inputs["pixel_values"], inputs["image_grid_thw"],
            inputs["lang_tokens"], inputs["lang_masks"], inputs["state"], inputs["actions"],
            noise=inputs["noise"], time=inputs["time"])
    paths = ["und", "gen", "act"]
    for name, e in zip(paths, captured["embeds"]):
        expected[f"train.embeds.{name}"] = e
    for layer, outs in enumerate(layer_outputs):
        for name, o in zip(paths, outs):
            expected[f"train.layers.{layer}.{name}"] = o
    for name, o in zip(paths, captured["final"]):
        expected[f"train.final.{name}"] = o
    expected["train.position_ids"] = captured["position_ids"]
    expected["train.loss_action"] = loss_action
    expected["train.pred_latents"] = captured["pred_latents"]
    expected["train.loss_gen"] = loss_gen.reshape(1)

    mod.compute_layer_complete = original_layer
    model.decode_cosmos = original_decode
    model.qwen3_vl_with_expert.forward = original_forward
    velocities = []
    original_denoise = model.denoise_step

    def recording_denoise(*args):
        v = original_denoise(*args)
        velocities.append(v.clone())
        return v

    model.denoise_step = recording_denoise
    with torch.no_grad():
        actions, _ = model.sample_actions(
            inputs["images"], inputs["img_masks"], inputs["pixel_values"], inputs["image_grid_thw"],
            inputs["lang_tokens"], inputs["lang_masks"], inputs["state"], noise=inputs["sample_noise"])
    expected["sample.actions"] = actions
    expected["sample.velocity.0"] = velocities[0]
    expected["sample.velocity.9"] = velocities[-1]

    # The training forward's velocity: from the same modules, for the given noise and time.
    with torch.no_grad():
        suffix_out = captured["final"][2][:, -CHUNK:]
        expected["train.velocity"] = model.action_out_proj(suffix_out)

    model.denoise_step = original_denoise
    return expected


def policy_config():
    return types.SimpleNamespace(
        qwen3_vl_variant=f"qwen3_vl_{TEXT['num_hidden_layers']}l",
        action_expert_variant=f"qwen3_{TEXT['num_hidden_layers']}l",
        dtype="float32", compile_model=False, scale_factor=SCALE, max_action_dim=ACTION_DIM,
        max_state_dim=STATE_DIM, chunk_size=CHUNK, min_period=4e-3, max_period=4.0,
        num_inference_steps=10, freeze_vision_encoder=False, train_expert_only=False,
        train_vlm_only=False, time_sampling_beta_alpha=1.5, time_sampling_beta_beta=1.0,
        time_sampling_scale=0.999, time_sampling_offset=0.001,
    )


def QwenA1(mod, config):  # noqa: N802  (upstream's class, in eval mode)
    return mod.QwenA1(config).eval()


def main():
    install_patched_qwen3_vl()
    mod = load_upstream()
    config = policy_config()
    torch.manual_seed(0)
    model = QwenA1(mod, config)
    model.cosmos.to(torch.float32)
    generator = torch.Generator().manual_seed(1234)
    randomize(model, generator)
    inputs = build_inputs(generator)
    with torch.no_grad():
        inputs["gen_latents"] = model.get_cosmos_features(inputs["images"])

    expected = run_all(mod, model, inputs)
    state = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    tied = "model.qwen3_vl_with_expert.und_expert.model.language_model.embed_tokens.weight"
    del state[tied]  # upstream's files keep the tied lm_head and drop the embedding
    os.makedirs(os.path.join(OUT, "checkpoint"), exist_ok=True)
    save_file(state, os.path.join(OUT, "checkpoint/model.safetensors"))
    save_file({k: v.contiguous() for k, v in inputs.items()}, os.path.join(OUT, "inputs.safetensors"))
    save_file({k: v.contiguous() for k, v in expected.items()}, os.path.join(OUT, "expected.safetensors"))

    # A PEFT LoRA on every module robofl adapts, and the action head as modules to save.
    class Policy(torch.nn.Module):  # upstream's QwenA1Policy holds QwenA1 as `model`
        def __init__(self, inner):
            super().__init__()
            self.model = inner

    names = [n for n, _ in model.named_modules()]
    projections = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
    targets = sorted(f"model.{n}" for n in names
                     if n.split(".")[-1] in projections and ".layers." in n and "visual" not in n)
    targets.append("model.state_proj")
    head = [f"model.{n}" for n in ("action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out")]
    peft_config = peft.LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=targets,
                                  modules_to_save=head, init_lora_weights=False)
    wrapped = peft.get_peft_model(Policy(model), peft_config)
    for name, p in wrapped.named_parameters():
        if "lora_" in name or "modules_to_save" in name:
            p.data = 0.3 * torch.randn(p.shape, generator=generator) / np.sqrt(p.shape[-1])
    wrapped.save_pretrained(os.path.join(OUT, "peft_adapter"))
    os.remove(os.path.join(OUT, "peft_adapter", "README.md"))  # peft's model-card template
    expected_peft = run_all(mod, model, inputs)
    save_file({k: v.contiguous() for k, v in expected_peft.items()}, os.path.join(OUT, "expected_peft.safetensors"))

    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=UPSTREAM, capture_output=True, text=True).stdout
    print("upstream InternRobotics/InternVLA-A1 commit:", commit.strip() or "(not a git checkout)")
    print("torch", torch.__version__, "transformers", transformers.__version__,
          "safetensors", safetensors.__version__, "numpy", np.__version__, "peft", peft.__version__)
    print("weights:", len(state), "tensors,", sum(v.numel() for v in state.values()), "values")
    for label, values in (("base", expected), ("peft", expected_peft)):
        for name in sorted(values):
            t = values[name].double()
            print(f"{label} {name}: shape {tuple(t.shape)} sum {t.sum().item():.8e} abs-mean {t.abs().mean().item():.8e}")


if __name__ == "__main__":
    main()
