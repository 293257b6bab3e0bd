"""Checks a PEFT directory written by `robofl export --peft` against upstream, in the
throwaway venv of make_fixture.py (never in CI):

    robofl import --peft tests/reference/internvla/peft_adapter \\
        --model tests/reference/internvla/tiny.toml --out /tmp/adapter.safetensors
    robofl export --peft /tmp/exported --adapter /tmp/adapter.safetensors
    robofl parity --base tests/reference/internvla/checkpoint --model tests/reference/internvla/tiny.toml \\
        --inputs tests/reference/internvla/inputs.safetensors --peft /tmp/exported --out /tmp/ours.safetensors
    /tmp/ref-venv/bin/python tests/reference/internvla/check_peft_export.py UPSTREAM_CHECKOUT \\
        /tmp/exported /tmp/ours.safetensors > tests/reference/internvla/check_peft_export.out

It loads the fixture's weights into upstream's model, puts the exported adapter on it with
`peft` (reporting missing and unexpected keys), runs upstream's forward and sampling, and
prints each intermediate's relative error against robofl's.
"""
import os
import sys

import numpy as np
import peft
import torch
from safetensors.torch import load_file

sys.argv, args = sys.argv[:2], sys.argv[2:]
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_fixture as fx  # noqa: E402  (reads UPSTREAM from argv[1])


def main():
    exported, ours_file = args
    fx.install_patched_qwen3_vl()
    mod = fx.load_upstream()
    config = fx.policy_config()
    torch.manual_seed(0)
    model = fx.QwenA1(mod, config)
    model.cosmos.to(torch.float32)
    weights = load_file(os.path.join(fx.OUT, "checkpoint/model.safetensors"))
    weights = {k[len("model."):]: v for k, v in weights.items()}
    lm_head = weights["qwen3_vl_with_expert.und_expert.lm_head.weight"]
    weights["qwen3_vl_with_expert.und_expert.model.language_model.embed_tokens.weight"] = lm_head
    result = model.load_state_dict(weights, strict=True)
    print("base weights:", result)

    class Policy(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.model = inner

    peft_config = peft.PeftConfig.from_pretrained(exported)
    wrapped = peft.get_peft_model(Policy(model), peft_config)
    state = load_file(os.path.join(exported, "adapter_model.safetensors"))
    loaded = peft.set_peft_model_state_dict(wrapped, state)
    missing = [k for k in loaded.missing_keys if "lora_" in k or "modules_to_save" in k]
    print("peft", peft.__version__, "adapter keys:", len(state), "missing:", missing,
          "unexpected:", loaded.unexpected_keys)
    inputs = load_file(os.path.join(fx.OUT, "inputs.safetensors"))
    upstream = fx.run_all(mod, model, inputs)
    ours = load_file(ours_file)
    worst = 0.0
    for name in sorted(upstream):
        a, b = ours[name].double(), upstream[name].double()
        if a.dtype.is_floating_point and name != "train.position_ids":
            err = ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()
        else:
            err = 0.0 if torch.equal(ours[name], upstream[name]) else float("inf")
        worst = max(worst, err)
        print(f"{name}: {err:.2e}")
    print(f"worst relative error {worst:.2e}")


if __name__ == "__main__":
    main()
