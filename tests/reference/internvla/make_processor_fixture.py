"""Reference values for robofl's port of upstream's image preprocessing: LeRobot's
`resize_with_pad` (upstream's `src/lerobot/transforms/utils.py`, loaded from its file)
followed by transformers' `Qwen2VLImageProcessorFast`, which Qwen3-VL-2B's processor uses
(patch 16, merge 2, temporal patch 2, mean = std = 0.5, 65 536 ≤ area ≤ 16 777 216), called
as upstream calls it (`do_rescale=False` on [0, 1] frames). Small sizes here; two cases,
one up-sampling and one down-sampling in the smart resize. Run once, in the throwaway
venv of make_fixture.py:

    /tmp/ref-venv/bin/python tests/reference/internvla/make_processor_fixture.py UPSTREAM_CHECKOUT \\
        > tests/reference/internvla/make_processor_fixture.out

Writes processor.safetensors: per case `case{k}.cameras` (views, 3, H, W), `case{k}.padded`,
`case{k}.pixel_values`, `case{k}.image_grid_thw`; the sizes of each case are printed and
stated again in the Rust test.
"""
import importlib.util
import os
import sys

import torch
import transformers
from safetensors.torch import save_file
from transformers.models.qwen2_vl.image_processing_qwen2_vl import smart_resize
from transformers.models.qwen2_vl.image_processing_qwen2_vl_fast import Qwen2VLImageProcessorFast

UPSTREAM = os.path.abspath(sys.argv[1])
OUT = os.path.dirname(os.path.abspath(__file__))
CASES = [
    dict(image_size=32, min_pixels=48 * 48, max_pixels=4096 * 4096, camera=(40, 56)),
    dict(image_size=32, min_pixels=8 * 8, max_pixels=16 * 16, camera=(64, 48)),
]


def main():
    spec = importlib.util.spec_from_file_location("lerobot_transforms_utils",
                                                  os.path.join(UPSTREAM, "src/lerobot/transforms/utils.py"))
    utils = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(utils)
    generator = torch.Generator().manual_seed(7)
    out = {}
    for k, case in enumerate(CASES):
        processor = Qwen2VLImageProcessorFast(
            patch_size=4, temporal_patch_size=2, merge_size=2, image_mean=[0.5] * 3, image_std=[0.5] * 3,
            size={"shortest_edge": case["min_pixels"], "longest_edge": case["max_pixels"]})
        cameras = torch.rand(3, 3, *case["camera"], generator=generator)
        padded = utils.resize_with_pad(cameras, case["image_size"], case["image_size"], "bilinear")
        result = processor(list(padded), do_rescale=False, return_tensors="pt")
        out[f"case{k}.cameras"] = cameras
        out[f"case{k}.padded"] = padded
        out[f"case{k}.pixel_values"] = result["pixel_values"]
        out[f"case{k}.image_grid_thw"] = result["image_grid_thw"]
        print(f"case {k}: {case} -> pixel_values {tuple(result['pixel_values'].shape)}, "
              f"grids {result['image_grid_thw'].tolist()}, sum {result['pixel_values'].double().sum().item():.8e}")
    save_file({k: v.contiguous() for k, v in out.items()}, os.path.join(OUT, "processor.safetensors"))
    print("smart_resize", smart_resize(224, 224, 32, 65536, 16777216), smart_resize(480, 640, 32, 65536, 16777216),
          smart_resize(1000, 100, 28, 3136, 100000), smart_resize(32, 32, 8, 64, 256))
    print("torch", torch.__version__, "transformers", transformers.__version__)


if __name__ == "__main__":
    main()
